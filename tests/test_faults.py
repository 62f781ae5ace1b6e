"""The faults a long run meets, each done for real: a Ctrl-C sent to a training process, an
adaptation interrupted and resumed, a write refused for lack of space or permission, a registry
that cannot be written. Each gets one line and its exit code, and loses nothing.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from transfer.errors import RunInterrupted
from transfer.jobs.adaptation import adapt, plan_adaptation
from transfer.jobs.training import resume
from transfer.requests import AdaptRequest
from transfer.runs.checkpoints import load_checkpoint
from transfer.runs.store import RunStore

CLI = [sys.executable, "-c", "import cli; cli.main()"]
ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


def _wait_for(pred, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while not pred():
        assert proc.poll() is None, (
            f"exited early with {proc.returncode}: {proc.stderr.read() if proc.stderr else ''}"
        )
        assert time.monotonic() - t0 < timeout, "timed out waiting"
        time.sleep(0.2)


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _checkpoints(db: Path) -> list[dict]:
    if not db.exists():
        return []
    try:
        store = RunStore.open(db)
        return [c for r in store.list_runs() for c in store.checkpoints(r["id"])]
    except Exception:  # the registry is being created by the child
        return []


def test_ctrl_c_prints_the_step_reached_and_the_resume_command(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    cmd = [
        *CLI,
        "pretrain",
        "--preset",
        "smoke",
        "--set",
        "ppo.total_steps=4096",
        "--set",
        "run.checkpoint_every=64",
        "--db",
        str(db),
    ]
    proc = subprocess.Popen(
        cmd,
        cwd=tmp_path,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        # A terminal's default: a suite started in the background (`make test &`) runs with SIGINT
        # ignored, which its children inherit, and Python then installs no KeyboardInterrupt.
        preexec_fn=_default_sigint,
    )
    _wait_for(lambda: len(_checkpoints(db)) >= 1, proc)
    # as a terminal's Ctrl-C: the whole process group, sampler workers included
    os.killpg(proc.pid, signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    (run,) = RunStore.open(db).list_runs()
    assert run["status"] == "failed"
    newest = RunStore.open(db).checkpoints(run["id"])[-1]["step"]
    assert lines[0].startswith(f"interrupted: run {run['id']} at step ")
    assert (
        f"`transfer resume {run['id']} --db {db}` continues it from its checkpoint at step {newest}"
        in lines[0]
    )
    # The command it names finishes the run.
    done = subprocess.run(
        [*CLI, "resume", run["id"], "--db", str(db)],
        cwd=tmp_path,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert RunStore.open(db).get(run["id"])["status"] == "finished"


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    db = tmp_path_factory.mktemp("faults") / "runs.db"
    done = subprocess.run(
        [*CLI, "pretrain", "--preset", "smoke", "--db", str(db)],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    (run,) = RunStore.open(db).list_runs("pretrain")
    return db, run["id"]


def test_an_interrupted_adaptation_resumes_under_its_own_freeze_plan(source: tuple[Path, str]) -> None:
    db, src = source
    sets = [
        "ppo.workers=0",
        "ppo.num_envs=2",
        "ppo.rollout_stages=[[8, 0]]",
        "ppo.total_steps=64",
        "run.checkpoint_every=16",
        "run.eval_episodes=0",
    ]
    plan = plan_adaptation(
        RunStore.open(db),
        AdaptRequest(src, "pybullet-houses", "policy,codebook", preset="smoke", overrides=tuple(sets)),
    )
    updates = []

    def interrupt(stats) -> None:
        updates.append(stats.step)
        if len(updates) == 2:
            raise KeyboardInterrupt

    with pytest.raises(RunInterrupted) as got:
        adapt(plan, RunStore.open(db), on_update=interrupt)
    run = got.value.run
    store = RunStore.open(db)
    assert store.get(run)["status"] == "failed" and got.value.checkpoint == store.checkpoints(run)[-1]["step"]
    resume(run, RunStore.open(db))
    row = RunStore.open(db).get(run)
    assert row["status"] == "finished" and row["summary"]["adapt/frozen_identical"] is True
    before = load_checkpoint(store.checkpoints(src)[-1]["path"]).model_state
    after = load_checkpoint(RunStore.open(db).checkpoints(run)[-1]["path"]).model_state
    frozen = [
        n for n in after if n.split(".")[0] in ("backbone", "gru", "actor", "critic", "codes", "upsample")
    ]
    assert frozen and all(torch.equal(before[n], after[n]) for n in frozen), (
        "a frozen tensor moved across the resume"
    )
    assert not torch.equal(before["compressor.0.weight"], after["compressor.0.weight"])


def test_a_full_disk_while_checkpointing_gives_one_line_and_keeps_the_newest_complete_checkpoint(
    tmp_path: Path, monkeypatch
) -> None:
    import errno

    from typer.testing import CliRunner

    from cli import app
    from transfer.runs import checkpoints

    db = tmp_path / "runs.db"
    real = checkpoints._write

    def full_after_the_first(path: Path, data: bytes) -> None:
        if ".tmp-step-000000000064" not in str(path.parent):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        real(path, data)

    monkeypatch.setattr(checkpoints, "_write", full_after_the_first)
    args = [
        "pretrain",
        "--preset",
        "smoke",
        "--set",
        "run.checkpoint_every=64",
        "--set",
        "ppo.workers=0",
        "--db",
        str(db),
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert (
        "error: cannot write " in lines[-1] and "step-000000000128: no space left on the device" in lines[-1]
    ), result.output
    assert "a checkpoint needs about" in lines[-1] and "Traceback" not in result.output
    store = RunStore.open(db)
    (run,) = store.list_runs()
    assert run["status"] == "failed"
    assert [c["step"] for c in store.checkpoints(run["id"])] == [64]
    assert load_checkpoint(store.checkpoints(run["id"])[0]["path"]).step == 64
    assert not [p for p in (db.parent).rglob(".tmp-step-*")], "a partial checkpoint was left behind"
    monkeypatch.setattr(checkpoints, "_write", real)
    resume(run["id"], RunStore.open(db))
    assert RunStore.open(db).get(run["id"])["status"] == "finished"


def _read_only(folder: Path):
    """Make `folder` refuse writes for real: a read-only bind mount as root (root ignores modes), else mode 0555."""
    import contextlib

    @contextlib.contextmanager
    def ro():
        if os.geteuid() == 0:
            subprocess.run(["mount", "--bind", str(folder), str(folder)], check=True)
            try:
                subprocess.run(["mount", "-o", "remount,ro,bind", str(folder)], check=True)
                yield
            finally:
                subprocess.run(["umount", str(folder)], check=True)
        else:
            folder.chmod(0o555)
            try:
                yield
            finally:
                folder.chmod(0o755)

    return ro()


def test_a_registry_that_cannot_be_written_says_not_writable_with_its_path(tmp_path: Path) -> None:
    folder = tmp_path / "reg"
    folder.mkdir()
    RunStore.open(folder / "runs.db").close()
    with _read_only(folder):
        for db, words in (
            (folder / "runs.db", "is not writable"),
            (folder / "new.db", "is not writable"),
            (folder / "sub" / "runs.db", "cannot write"),
        ):
            done = subprocess.run(
                [*CLI, "pretrain", "--preset", "smoke", "--db", str(db)],
                env=ENV,
                capture_output=True,
                text=True,
                timeout=120,
            )
            assert done.returncode == 2, done.stderr
            lines = done.stderr.strip().splitlines()
            assert len(lines) == 1 and words in lines[0] and str(db) in lines[0], done.stderr


@pytest.mark.fast
def test_capped_lists_show_the_ends_and_the_count() -> None:
    from transfer.errors import capped

    assert capped([1, 2, 3]) == "1, 2, 3"
    assert capped(range(7)) == "0, 1, 2, 3, 4, 5, 6"
    assert capped(range(157)) == "0, 1, 2, ..., 154, 155, 156 (157 in all)"


def test_a_truncated_newest_checkpoint_is_refused_with_a_short_list(tmp_path: Path) -> None:
    from transfer.errors import UserError
    from transfer.runs.checkpoints import save_checkpoint
    from transfer.runs.folders import MODEL, checkpoint_dir
    from transfer.runs.refs import choose_checkpoint

    db = tmp_path / "runs.db"
    store = RunStore.open(db)
    run = store.create_run("pretrain", {"model": {}}, seed=0)
    for step in range(128, 128 * 41, 128):  # 40 checkpoints
        store.add_checkpoint(
            run, step, save_checkpoint(checkpoint_dir(db, run), step, {"w": torch.zeros(2)}, {}, {}, {}), {}
        )
    newest = Path(store.checkpoints(run)[-1]["path"]) / MODEL
    newest.write_bytes(newest.read_bytes()[:10])  # cut short, as a crash mid-copy would
    with pytest.raises(UserError) as got:
        choose_checkpoint(store, run, "latest", f"--from {run}")
    text = str(got.value)
    assert "the newest complete one is step 4992" in text and "(40 in all)" in text and "1024" not in text
    assert len(text) < 400, text


@pytest.mark.fast
def test_retention_keeps_the_newest_and_every_named_step() -> None:
    from transfer.runs.retention import to_drop

    assert to_drop([64, 128, 192, 256, 320], 3, set()) == [64, 128]
    assert to_drop([64, 128, 192, 256, 320], 3, {64}) == [128]
    assert to_drop([64, 128], 3, set()) == []


def test_retention_never_deletes_a_checkpoint_another_row_names(tmp_path: Path) -> None:
    from transfer.runs.checkpoints import save_checkpoint
    from transfer.runs.folders import checkpoint_dir
    from transfer.runs.retention import prune

    db = tmp_path / "runs.db"
    store = RunStore.open(db)
    run = store.create_run("pretrain", {"model": {}}, seed=0)
    for step in range(100, 1100, 100):
        store.add_checkpoint(
            run, step, save_checkpoint(checkpoint_dir(db, run), step, {"w": torch.zeros(2)}, {}, {}, {}), {}
        )
    store.create_run(
        "eval",
        {
            "run": run,
            "checkpoint": 200,
            "domain": "pybullet-houses",
            "split": "val",
            "episodes": 1,
            "seed": 0,
        },
        seed=0,
    )
    store.create_run("adapt", {"adapt": {"source": run, "checkpoint": 300}}, seed=0, parent=run)
    store.create_run("pretrain", {"model": {}}, seed=0, parent=run, parent_step=400)
    assert prune(store, run, 3) == [100, 500, 600, 700]
    kept = [c["step"] for c in store.checkpoints(run)]
    assert kept == [200, 300, 400, 800, 900, 1000]
    assert sorted(int(p.name.split("-")[1]) for p in checkpoint_dir(db, run).iterdir()) == kept
    # A sweep trial's run keeps every checkpoint: its adaptation curve evaluates each.
    trial_run = store.create_run("adapt", {"adapt": {"source": run, "checkpoint": 1000}}, seed=0, parent=run)
    for step in (10, 20, 30, 40, 50):
        store.add_checkpoint(
            trial_run,
            step,
            save_checkpoint(checkpoint_dir(db, trial_run), step, {"w": torch.zeros(2)}, {}, {}, {}),
            {},
        )
    with store.write() as w:
        w.execute(
            "INSERT INTO sweeps (id, key, config, status, created) VALUES ('s-1', 'k', '{}', 'running', 0)"
        )
        w.execute(
            "INSERT INTO trials (sweep, lr, seed, status, run) VALUES ('s-1', 0.001, 0, 'running', ?)",
            [trial_run],
        )
    assert prune(store, trial_run, 1) == []


def test_a_long_smoke_run_keeps_its_newest_few_checkpoints(tmp_path: Path) -> None:
    from transfer.runs.folders import checkpoint_dir

    db = tmp_path / "runs.db"
    sets = [
        "--set",
        "ppo.total_steps=1024",
        "--set",
        "run.checkpoint_every=64",
        "--set",
        "ppo.workers=0",
        "--set",
        "run.eval_episodes=0",
    ]
    done = subprocess.run(
        [*CLI, "pretrain", "--preset", "smoke", *sets, "--db", str(db)],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    (run,) = RunStore.open(db).list_runs()
    steps = [c["step"] for c in RunStore.open(db).checkpoints(run["id"])]
    assert steps == [896, 960, 1024]
    assert len(list(checkpoint_dir(db, run["id"]).iterdir())) == 3


class _BreaksOnThirdEpisode:
    """The expert, until its third episode, where its planner raises as a sim fault would."""

    name = "expert"

    def __init__(self) -> None:
        from transfer.jobs.agents import ExpertAgent

        self.inner, self.episodes = ExpertAgent(), 0

    def reset(self, env) -> None:
        self.episodes += 1
        self.inner.reset(env)

    def act(self, obs: dict, env) -> int:
        if self.episodes == 3:
            raise RuntimeError("the simulator lost its scene")
        return self.inner.act(obs, env)


def test_an_evaluation_that_fails_mid_way_keeps_and_reports_the_episodes_it_finished(monkeypatch) -> None:
    from typer.testing import CliRunner

    import transfer.jobs.episodes
    from cli import app

    monkeypatch.setattr(transfer.jobs.episodes, "make_agent", lambda name, seed=0: _BreaksOnThirdEpisode())
    result = CliRunner().invoke(
        app,
        ["eval", "--domain", "pybullet-houses", "--agent", "expert", "--episodes", "5", "--resolution", "32"],
    )
    assert result.exit_code == 2, result.output
    # the table's title, wrapped by the terminal width
    assert "the 2 episodes before" in " ".join(result.output.split())
    last = result.output.strip().splitlines()[-1]
    assert last.startswith(
        "error: episode 2 (seed 2) failed: the simulator lost its scene; the 2 episodes before it are kept (SR 1.000"
    )
    assert "Traceback" not in result.output


@pytest.mark.fast
def test_a_yaml_config_loads_in_the_default_set_up(tmp_path: Path) -> None:
    from transfer.config import load_config

    path = tmp_path / "x.yaml"
    path.write_text("ppo:\n  total_steps: 1234\n  lr: 2.0e-4\nmodel:\n  bottleneck: none\n")
    cfg = load_config("smoke", path)
    assert (cfg.ppo.total_steps, cfg.ppo.lr, cfg.model.bottleneck) == (1234, 2e-4, "none")
