"""The representation analyses (the paper's section 4.3): linear probes, nearest neighbours, XGradCAM,
and the three commands on the shipped pair with small frame counts."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from torch import nn
from typer.testing import CliRunner

from cli import app
from domains.registry import domain_spec, make_env
from domains.spec import object_aabb
from domains.task import ObjectNavEnv
from transfer.analysis.frames import DISTANCE_BINS, FrameSet, collect_frames, labels_at
from transfer.analysis.nearest import agreement, choose_queries, nearest, nearest_euclidean
from transfer.analysis.probes import fit_probe, predict, score_probe, scores
from transfer.analysis.xgradcam import xgradcam

runner = CliRunner()
PAIR = "pretrained:baseline-2m,pretrained:codebook-2m"


@pytest.mark.fast
def test_a_probe_reads_a_linear_label_and_not_noise() -> None:
    """Labels that are a linear function of the embedding score near 1; labels independent of it near chance."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1200, 20, generator=g)
    w = torch.randn(20, 3, generator=g)
    fit, held = slice(0, 800), slice(800, None)
    for kind, y, classes in (
        ("binary", (x @ w[:, 0] > 0).float(), 0),
        ("multilabel", (x @ w > 0).float(), 0),
        ("multiclass", (x @ w).argmax(1), 3),
    ):
        probe = fit_probe(x[fit], y[fit], kind, classes)  # type: ignore[arg-type]
        acc, f1 = scores(predict(probe, x[held], kind), y[held].numpy(), kind, classes)  # type: ignore[arg-type]
        # Exact match needs all 3 labels of a frame right: ~0.97 a label gives ~0.91 for the three.
        assert acc > (0.85 if kind == "multilabel" else 0.9) and f1 > 0.9, (kind, acc, f1)
    noise = (torch.rand(1200, generator=g) < 0.5).float()
    probe = fit_probe(x[fit], noise[fit], "binary")
    acc, _ = scores(predict(probe, x[held], "binary"), noise[held].numpy(), "binary")
    assert abs(acc - 0.5) < 0.08, acc


@pytest.mark.fast
def test_the_scores_are_the_documented_ones_with_intervals() -> None:
    y = np.array([[1, 0, 0], [1, 1, 0], [0, 0, 1], [0, 0, 0]], bool)
    p = np.array([[1, 0, 0], [1, 0, 0], [0, 0, 1], [0, 1, 0]], bool)
    acc, f1 = scores(p, y, "multilabel")
    assert acc == 0.5  # exact match: frames 0 and 2
    assert f1 == pytest.approx(2 * 3 / (2 * 3 + 1 + 1))  # micro: tp 3, fp 1, fn 1
    acc, f1 = scores(np.array([0, 1, 2, 2]), np.array([0, 1, 1, 2]), "multiclass", 3)
    assert acc == 0.75 and f1 == pytest.approx(np.mean([1.0, 2 / 3, 2 / 3]))
    s = score_probe(np.array([1, 0, 1, 1] * 25, bool), np.array([1, 0, 0, 1] * 25, bool), "binary")
    assert s.accuracy == 0.75 and s.accuracy_ci[0] <= 0.75 <= s.accuracy_ci[1] and s.scored == 100


@pytest.mark.fast
def test_a_frames_neighbours_start_with_itself() -> None:
    rng = np.random.default_rng(0)
    e = rng.normal(size=(50, 8))
    e[7] = e[3]  # an exact copy further on: the frame's own row still comes first
    found = nearest(e, e[[3, 10]], 4)
    assert found[0, 0] == 3 and found[0, 1] == 7 and found[1, 0] == 10
    assert nearest(e * 100.0, e[[10]], 1)[0, 0] == 10  # cosine: scale does not matter
    codes = e[[5, 9]] + 1e-3
    assert nearest_euclidean(e, codes, 1)[:, 0].tolist() == [5, 9]
    labels = np.array([0, 0, 1, 1])
    # query 0: 1 of 2; query 3: 0 of 2
    assert agreement(np.array([[1, 2], [0, 1]]), np.array([0, 3]), labels) == 0.25
    q = choose_queries(np.arange(50) % 5 == 0, 6, seed=1)
    assert len(set(q.tolist())) == 6 and (q % 5 == 0).sum() == 3


@pytest.mark.fast
def test_xgradcam_peaks_where_the_output_reads() -> None:
    """The score sums the layer's activations over one region; the red patch lies in it, a green one outside."""
    x = torch.zeros(1, 3, 14, 14)
    x[0, 0, 2:5, 9:12] = 1.0  # red, inside the read region
    x[0, 1, 8:12, 1:5] = 1.0  # green, outside it
    layer = nn.Conv2d(3, 3, 1, bias=False)
    with torch.no_grad():
        layer.weight.copy_(torch.eye(3)[:, :, None, None])
    cam = xgradcam(lambda inp: layer(inp)[:, :, 1:6, 8:13].sum(dim=(1, 2, 3)), layer, x)
    assert cam.shape == (1, 14, 14)
    peak = np.unravel_index(int(cam[0].argmax()), (14, 14))
    assert 2 <= peak[0] < 5 and 9 <= peak[1] < 12
    assert float(cam[0, 8:12, 1:5].max()) < 0.01  # the distractor gets nothing
    assert xgradcam(lambda inp: layer(inp).sum(dim=(1, 2, 3)), layer, x, size=(28, 28)).shape == (1, 28, 28)


def test_the_labels_match_a_hand_built_house() -> None:
    """A generated house stripped to one object, the goal: walked to it by the expert, the frame's labels
    say that object alone shows, that Done would succeed, and the camera's distance to its box (computed
    here from the spec); turned away from it, nothing shows and Done would fail."""
    base = make_env("pybullet-houses", "val", resolution=64)
    base.reset(seed=4)
    goal, house = base.episode.goal, base.scene.house
    base.close()
    only = house.model_copy(update={"objects": tuple(o for o in house.objects if o.category == goal)[:1]})
    env = ObjectNavEnv(domain_spec("pybullet-houses", 64), "val", house_spec=only)
    try:
        env.reset(seed=0)
        assert env.episode.goal == goal  # the one category the house holds
        for a in env.expert_plan().actions[:-1]:
            env.step(env.actions.index(a))
        categories = {o.id: o.category for o in only.objects}
        showing, visible, distance = labels_at(env, categories)
        ep, h = env.episode, env.domain.camera.height
        lo, hi = object_aabb(only.objects[0])
        own = math.dist((ep.pose.x, ep.pose.y, h), np.clip((ep.pose.x, ep.pose.y, h), lo, hi))
        assert showing == {goal} and visible and distance <= 1.0
        assert distance == pytest.approx(own, abs=1e-6)
        for _ in range(180 // env.domain.motion.turn_deg):
            env.step(env.actions.index("RotateLeft"))
        showing, visible, _ = labels_at(env, categories)
        assert showing == set() and not visible
    finally:
        env.close()


def test_a_frame_set_is_labelled_and_split_by_house() -> None:
    frames = collect_frames("pybullet-houses", "val", 96, seed=0)
    assert len(frames) == 96 and frames.frames.shape == (96, 64, 64, 3)
    assert frames.objects.shape == (96, len(frames.categories)) and frames.goal_presence.shape == (96, 16)
    fit = frames.fit_mask()
    assert not set(frames.houses[fit].tolist()) & set(frames.houses[~fit].tolist())
    bins = frames.distance_bin()
    assert set(bins.tolist()) <= {-1, 0, 1, 2, 3, 4} and np.all(
        (bins >= 0) == (frames.distance < DISTANCE_BINS[-1])
    )
    again = collect_frames("pybullet-houses", "val", 96, seed=0)
    assert np.array_equal(again.frames, frames.frames) and again.goals == frames.goals  # seeded
    assert isinstance(frames, FrameSet)


def test_probe_writes_the_table_for_the_shipped_pair(tmp_path: Path, one_thread: None) -> None:
    out = tmp_path / "probe"
    result = runner.invoke(
        app,
        ["probe", "--agents", PAIR, "--frames", "300", "--out", str(out), "--db", str(tmp_path / "runs.db")],
    )
    assert result.exit_code == 0, result.output
    table = json.loads((out / "probe.json").read_text())
    assert [r["task"] for r in table["rows"]] == [
        "object presence",
        "goal presence",
        "goal visibility",
        "distance to goal",
    ]
    assert table["columns"] == [
        "pretrained:baseline-2m E",
        "pretrained:codebook-2m Ê",
        "pretrained:codebook-2m E",
    ]
    cell = table["rows"][2]["cells"]["pretrained:codebook-2m Ê"]
    assert 0 <= cell["accuracy_ci"][0] <= cell["accuracy"] <= cell["accuracy_ci"][1] <= 1
    assert (
        "paper: EmbCLIP" in (out / "probe.md").read_text()
        and r"\begin{tabular}" in (out / "probe.tex").read_text()
    )


def test_neighbours_and_gradcam_draw_their_grids(tmp_path: Path, one_thread: None) -> None:
    db = str(tmp_path / "runs.db")
    result = runner.invoke(
        app,
        [
            "neighbours",
            "--agents",
            PAIR,
            "--frames",
            "120",
            "--queries",
            "2",
            "--k",
            "3",
            "--out",
            str(tmp_path / "nn"),
            "--db",
            db,
        ],
    )
    assert result.exit_code == 0, result.output
    grid = Image.open(tmp_path / "nn" / "neighbours.png")
    codes = Image.open(tmp_path / "nn" / "codes-pretrained-codebook-2m.png")
    # 1 + 2 x 3 columns, 2 rows; 3 columns
    assert grid.width > 7 * 128 and grid.height > 2 * 128 and codes.width > 3 * 128
    stats = json.loads((tmp_path / "nn" / "neighbours.json").read_text())
    assert set(stats["agreement"]) == {
        "pretrained:baseline-2m (EmbCLIP)",
        "pretrained:codebook-2m (EmbCLIP-Codebook)",
    }
    assert all(0 <= v <= 1 for a in stats["agreement"].values() for v in a.values()) and set(
        stats["chance"]
    ) == {
        "same goal",
        "same goal-in-view",
        "same distance bin",
        "same house",
    }
    result = runner.invoke(
        app, ["gradcam", "--agents", PAIR, "--frames", "2", "--out", str(tmp_path / "cam"), "--db", db]
    )
    assert result.exit_code == 0, result.output
    assert Image.open(tmp_path / "cam" / "gradcam.png").width > 3 * 192  # the frame and two overlays


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["probe", "--agents", "r-nope"], "r-nope"),
        (["probe", "--agents", "pretrained:nope"], "pretrained:nope"),
        (["probe", "--domain", "mujoco"], "unknown domain 'mujoco'"),
        (["neighbours", "--split", "dev"], "unknown split 'dev'; allowed: train, val, test"),
        (["probe", "--frames", "10"], "--frames 10 is too few to fit a probe; allowed: at least 64"),
        (["gradcam", "--agents", ""], "no agents given"),
        (["probe", "--out", "{file}"], "exists and is not a folder"),
    ],
)
def test_bad_analysis_input_is_one_line_and_exit_2(tmp_path: Path, args: list[str], fragment: str) -> None:
    (tmp_path / "file").write_text("")
    args = [a.replace("{file}", str(tmp_path / "file")) for a in args]
    out = [] if "--out" in args else ["--out", str(tmp_path / "out")]
    result = runner.invoke(app, [*args, *out, "--db", str(tmp_path / "runs.db")])
    assert result.exit_code == 2 and result.stderr.count("\n") == 1 and fragment in result.stderr, (
        result.output
    )
    assert not (tmp_path / "out").exists()


def test_an_agent_on_privileged_frames_is_refused(tmp_path: Path) -> None:
    """The frame set is RGB: an oracle agent would read the wrong frames, so it is refused in one line."""
    db = str(tmp_path / "runs.db")
    result = runner.invoke(
        app, ["pretrain", "--preset", "smoke", "--set", "model.backbone=semantic_oracle", "--db", db]
    )
    assert result.exit_code == 0, result.output
    from transfer.runs.store import RunStore

    (run,) = RunStore.open(Path(db)).list_runs("pretrain")
    result = runner.invoke(
        app, ["probe", "--agents", run["id"], "--frames", "64", "--out", str(tmp_path / "p"), "--db", db]
    )
    assert result.exit_code == 2 and result.stderr.count("\n") == 1, result.output
    assert "reads privileged semantic frames (backbone semantic_oracle)" in result.stderr
