"""What people watch and share: a run's TensorBoard view (transfer.report.events), read back with
TensorBoard's own event reader (a real smoke pretrain writes it as it trains, `transfer tensorboard`
from the registry), and episode videos (transfer.jobs.videos), decoded back frame by frame."""

from __future__ import annotations

import json
import math
import shutil
import sqlite3
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli import app
from transfer.report.events import EVENTS, find_folder, folder_name
from transfer.report.video import gif_frames
from transfer.runs.store import RunStore

runner = CliRunner()


def read_events(db: Path, run: str) -> dict:
    """Scalars {tag: [(step, value)]}, histograms {tag: [(step, bucket counts)]} and texts of a run's folder."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    folder = find_folder(db, run)
    assert folder is not None, f"no event folder for {run}"
    acc = EventAccumulator(str(folder), size_guidance={"scalars": 0, "histograms": 0, "tensors": 0})
    acc.Reload()
    tags = acc.Tags()
    return {
        "scalars": {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in tags["scalars"]},
        "histograms": {
            t: [(e.step, list(e.histogram_value.bucket)) for e in acc.Histograms(t)]
            for t in tags["histograms"]
        },
        "texts": {
            t: [e.tensor_proto.string_val[0].decode() for e in acc.Tensors(t)] for t in tags["tensors"]
        },
        "folder": folder,
    }


def assert_scalars_are_the_registrys(db: Path, run: str) -> dict:
    """Every metric the registry holds of `run` is in its event files at the same steps, and nothing else
    at other steps: one value a step (a resumed run shows no step twice)."""
    store = RunStore.open(db)
    seen = read_events(db, run)
    names = {m["name"] for m in store.metrics(run)}
    assert names and names <= set(seen["scalars"])
    for name in names:
        want = [(m["step"], m["value"]) for m in store.metrics(run, name)]
        got = seen["scalars"][name]
        assert [s for s, _ in got] == [s for s, _ in want], name
        for (_, a), (_, b) in zip(got, want):
            assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-6, abs=1e-6), name
    return seen


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A registry with one finished smoke codebook pretrain (checkpoints at 64 and 128) and its val score."""
    db = tmp_path_factory.mktemp("trained") / "runs.db"
    sets = ["--set", "ppo.total_steps=128", "--set", "run.checkpoint_every=64"]
    result = runner.invoke(
        app, ["pretrain", "--preset", "smoke", "--model", "codebook", *sets, "--db", str(db)]
    )
    assert result.exit_code == 0, result.output
    return db


def _copy(db: Path, folder: Path) -> Path:
    """The registry alone, in `folder` (its checkpoint paths are absolute; its event files stay behind)."""
    dst = folder / "runs.db"
    with sqlite3.connect(db) as a, sqlite3.connect(dst) as b:
        a.backup(b)
    return dst


def test_a_run_writes_its_view_as_it_trains_and_transfer_tensorboard_writes_one_from_the_registry(
    trained: Path,
) -> None:
    db = trained
    store = RunStore.open(db)
    (row,) = store.list_runs("pretrain")
    run, summary = row["id"], row["summary"]
    seen = assert_scalars_are_the_registrys(db, run)
    assert seen["folder"].parent == db.parent / EVENTS and seen["folder"].name == folder_name(
        run, "EmbCLIP-Codebook"
    )
    # the end-of-training val score, at the step it scored, and its code usage as a histogram
    assert seen["scalars"]["val/success_rate"] == [(128, pytest.approx(summary["val/success_rate"]))]
    assert seen["scalars"]["val/spl"] == [(128, pytest.approx(summary["val/spl"]))]
    usage = store.get(summary["val_eval"])["summary"]["codebook/usage"]
    ((step, buckets),) = seen["histograms"]["codebook/usage"]
    assert (
        step == 128
        and buckets == pytest.approx(usage)
        and len(buckets) == row["config"]["model"]["codebook_size"]
    )
    assert seen["texts"]["label"] == ["EmbCLIP-Codebook"]

    # A later evaluation of an earlier checkpoint joins the view (a zero-shot one under its domain).
    scored = runner.invoke(
        app, ["eval", "--run", run, "--checkpoint", "64", "--episodes", "2", "--db", str(db)]
    )
    assert scored.exit_code == 0, scored.output
    later = read_events(db, run)["scalars"]
    # (in the order written: TensorBoard draws by step)
    assert sorted(s for s, _ in later["val/success_rate"]) == [64, 128]

    # From the registry alone: the same view, and a second call leaves it alone.
    shutil.rmtree(seen["folder"])
    again = runner.invoke(app, ["tensorboard", run, "--db", str(db)])
    assert again.exit_code == 0, again.output
    assert (
        f"{run}: " in again.stdout
        and "steps written to" in again.stdout
        and "tensorboard --logdir" in again.stdout
    )
    rebuilt = assert_scalars_are_the_registrys(db, run)
    assert sorted(rebuilt["scalars"]["val/success_rate"]) == sorted(later["val/success_rate"])
    assert rebuilt["histograms"]["codebook/usage"][-1][1] == pytest.approx(usage)
    assert "has event files already" in runner.invoke(app, ["tensorboard", run, "--db", str(db)]).stdout


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["r-00000000"], "r-00000000"),
        ([], "no run given"),
        (["EVAL"], "is an eval run; allowed: pretrain or adapt runs"),
    ],
)
def test_tensorboard_refuses_bad_runs_in_one_line_and_writes_nothing(
    tmp_path: Path, args: list[str], fragment: str
) -> None:
    db = tmp_path / "runs.db"
    store = RunStore.open(db)
    src = store.create_run("pretrain", {}, seed=0)
    evaluation = store.create_run("eval", {"run": src}, seed=0, parent=src)
    result = runner.invoke(
        app, ["tensorboard", *[evaluation if a == "EVAL" else a for a in args], "--db", str(db)]
    )
    assert (
        result.exit_code == 2 and fragment in result.stderr and len(result.stderr.strip().splitlines()) == 1
    )
    assert not (tmp_path / EVENTS).exists()
    missing = runner.invoke(app, ["tensorboard", src, "--db", str(tmp_path / "none.db")])
    assert (
        missing.exit_code == 2 and "no registry at" in missing.stderr and not (tmp_path / "none.db").exists()
    )


def _decoded(mp4: Path, gif: Path) -> tuple[int, tuple[int, ...], int]:
    """(MP4 frames, their shape, GIF frames), read back with imageio's ffmpeg and Pillow."""
    import imageio.v2 as imageio
    from PIL import Image

    with imageio.get_reader(mp4) as reader:
        shapes = [frame.shape for frame in reader.iter_data()]  # every frame decoded
    assert len(set(shapes)) == 1
    with Image.open(gif) as g:
        return len(shapes), shapes[0], g.n_frames


def test_render_video_is_one_frame_a_step_plus_the_first(tmp_path: Path) -> None:
    out = tmp_path / "render"
    result = runner.invoke(app, ["render", "--out", str(out), "--resolution", "32", "--video"])
    assert result.exit_code == 0, result.output
    steps = len(list((out / "frames").glob("*.png"))) - 1  # frames/ holds the start and one a step
    count, shape, gif_count = _decoded(out / "episode.mp4", out / "episode.gif")
    assert count == steps + 1 and gif_count == len(gif_frames(count)) and steps > 0
    assert shape[2] == 3 and shape[0] % 16 == 0 and shape[1] % 16 == 0 and shape[1] > shape[0]


def test_eval_videos_replay_the_recorded_episodes(trained: Path, tmp_path: Path) -> None:
    from transfer import api

    db = _copy(trained, tmp_path)
    (row,) = RunStore.open(db).list_runs("pretrain")
    before = {r["id"] for r in RunStore.open(db).list_runs("eval")}
    videos = tmp_path / "videos"
    args = [
        "eval",
        "--run",
        row["id"],
        "--episodes",
        "2",
        "--videos",
        "2",
        "--video-dir",
        str(videos),
        "--db",
        str(db),
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    store = RunStore.open(db)
    (evaluation,) = [r for r in store.list_runs("eval") if r["id"] not in before]
    played = store.episodes(evaluation["id"])
    assert len(played) == 2
    for ep in played:
        mp4 = videos / evaluation["id"] / f"episode-{ep['episode']:03d}.mp4"
        count, _, gif_count = _decoded(mp4, mp4.with_suffix(".gif"))
        assert count == len(ep["actions"]) + 1 and gif_count == len(gif_frames(count)), ep["episode"]
    # A record its replay does not walk again is refused, and nothing is written for it.
    with sqlite3.connect(db) as con:
        (text,) = con.execute(
            "SELECT actions FROM episodes WHERE run = ? AND episode = 0", [evaluation["id"]]
        ).fetchone()
        turned = [0 for _ in json.loads(text)]  # every step MoveAhead instead
        con.execute(
            "UPDATE episodes SET actions = ? WHERE run = ? AND episode = 0",
            [json.dumps(turned), evaluation["id"]],
        )
    tampered = tmp_path / "tampered"
    with pytest.raises(api.UserError, match="did not walk the recorded path; no video written"):
        api.eval_videos(RunStore.open(db), evaluation["id"], 1, tampered)
    assert not tampered.exists() or not any(tampered.iterdir())


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--videos", "-1", "--run", "RUN"], "--videos -1: allowed: 0 (none) or more episodes"),
        (["--videos", "1"], "--videos replays a recorded evaluation; allowed: with --run"),
        (["--videos", "1", "--run", "RUN", "--video-dir", "FILE"], "exists and is not a folder"),
    ],
)
def test_bad_video_options_exit_2_in_one_line_before_any_episode(
    trained: Path, tmp_path: Path, args: list[str], fragment: str
) -> None:
    db = _copy(trained, tmp_path)
    (row,) = RunStore.open(db).list_runs("pretrain")
    (tmp_path / "FILE").write_text("x")
    evals = len(RunStore.open(db).list_runs("eval"))
    args = [row["id"] if a == "RUN" else str(tmp_path / "FILE") if a == "FILE" else a for a in args]
    result = runner.invoke(app, ["eval", *args, "--episodes", "1", "--db", str(db)])
    assert (
        result.exit_code == 2 and fragment in result.stderr and len(result.stderr.strip().splitlines()) == 1
    )
    assert len(RunStore.open(db).list_runs("eval")) == evals  # nothing was played


def test_a_long_episodes_gif_keeps_every_kth_frame_and_the_last() -> None:
    assert gif_frames(17) == list(range(17))
    assert gif_frames(501) == list(range(0, 501, 4))  # the last frame falls on the stride
    assert gif_frames(502) == [*range(0, 502, 4), 501] and len(gif_frames(502)) <= 150 + 1
    assert gif_frames(300) == [*range(0, 300, 2), 299]
