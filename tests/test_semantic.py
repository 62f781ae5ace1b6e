"""Semantic frames and the semantic_oracle backbone: privileged perception, for diagnosis."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from domains.registry import DomainError, make_env
from domains.semantic import (
    DEPTH_UNIT,
    FLOOR,
    FLOOR_ID,
    OTHER,
    SEMANTIC_MARK,
    STRUCTURE,
    STRUCTURE_ID,
    class_table,
    decode,
    semantic_frame,
)
from domains.spec import GOAL_CATEGORIES
from transfer.learn.backbones import BackboneError, SemanticOracle


def test_a_semantic_frame_packs_classes_and_depth() -> None:
    classes = class_table({5: "Bed", 6: "Table", 9: "Apple"})
    assert classes == {5: GOAL_CATEGORIES.index("Bed") + 1, 6: OTHER, 9: GOAL_CATEGORIES.index("Apple") + 1}
    ids = np.array([[5, 6], [FLOOR_ID, STRUCTURE_ID]])
    depth = np.array([[0.5, 1.234], [9.0, 2.0]])
    frame = semantic_frame(ids, depth, classes)
    assert frame.dtype == np.uint8 and frame.shape == (2, 2, 3)
    assert frame[..., 0].tolist() == [[classes[5], OTHER], [FLOOR, STRUCTURE]]
    assert frame[..., 1].tolist() == [[25, 62], [255, 100]]  # 2 cm levels, 5.1 m and beyond clipped
    assert np.all(frame[..., 2] == SEMANTIC_MARK)
    cls, d = decode(frame)
    assert d[0, 0] == pytest.approx(0.5) and d[0, 1] == pytest.approx(1.24)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "invalid value encountered in cast"
        odd = semantic_frame(ids, np.array([[np.nan, 1.234], [9.0, 2.0]]), classes)
    assert odd[..., 1].tolist() == [[0, 62], [255, 100]]  # a NaN depth is level 0


def test_the_oracle_pools_a_hand_built_frame_into_the_policy_map() -> None:
    """A 14 x 14 frame: the top-left 2 x 2 pixels of each 2 x 2 cell block... built so every 7 x 7 cell is known."""
    bed = GOAL_CATEGORIES.index("Bed") + 1
    cls = np.full((14, 14), STRUCTURE, np.uint8)
    cls[:, :2] = bed  # column 0 of the map: all bed
    cls[12:, :] = FLOOR  # row 6: floor, except where the bed is
    cls[12:, :2] = bed
    depth_m = np.full((14, 14), 3.0)
    depth_m[:7, :2] = 0.8  # the bed's upper half within Done's 1 m reach
    frame = np.stack(
        [cls, np.rint(depth_m / DEPTH_UNIT).astype(np.uint8), np.full_like(cls, SEMANTIC_MARK)], -1
    )
    x = torch.from_numpy(frame[None]).permute(0, 3, 1, 2).float() / 255
    out = SemanticOracle()(x)[0]
    assert out.shape == (19 + 16 + 1, 7, 7)
    assert torch.allclose(out[:19].sum(0), torch.ones(7, 7))  # class fractions of each cell sum to 1
    assert torch.all(out[bed, :, 0] == 1) and torch.all(out[bed, :, 1:] == 0)
    assert torch.all(out[FLOOR, 6, 1:] == 1) and torch.all(out[STRUCTURE, :6, 1:] == 1)
    near_bed = out[19 + bed - 1]
    assert (
        near_bed[:3, 0].tolist() == [1.0, 1.0, 1.0]
        and near_bed[3, 0] == pytest.approx(0.5)
        and near_bed[4:, 0].sum() == 0
    )
    assert out[19 + 16, 0, 1] == pytest.approx(3.0 / 5.1, abs=1e-3)


def test_the_oracle_refuses_rgb_frames() -> None:
    env = make_env("pybullet-houses", "val", resolution=32)
    obs, _ = env.reset(seed=0)
    env.close()
    x = torch.from_numpy(obs["rgb"][None]).permute(0, 3, 1, 2).float() / 255
    with pytest.raises(BackboneError, match="not semantic frames"):
        SemanticOracle()(x)


@pytest.mark.parametrize("domain", ["pybullet-houses", "sapien-scenes"])
def test_the_semantic_env_shows_the_goal_where_done_succeeds(domain: str) -> None:
    """At the end of the expert's plan (Done succeeds there) the goal's class is in the frame, some of it within
    reach, with floor and structure around it. At the start, the bottom row is floor at the depth the camera's
    geometry gives: a ray alpha below the axis, pitched theta down, meets the floor h / sin(theta + alpha) away,
    which is that times cos(alpha) along the view axis."""
    env = make_env(domain, "val", resolution=64, observation="semantic")
    env.reset(seed=3)
    cam, pose = env.domain.camera, env.episode.pose
    alpha = math.atan(math.tan(math.radians(cam.vfov_deg / 2)) * 63 / 64)  # the bottom row's pixel centre
    theta = math.radians(pose.horizon)
    bottom = decode(env.observe(pose))
    assert np.all(bottom[0][-1] == FLOOR)
    assert bottom[1][-1].mean() == pytest.approx(
        cam.height * math.cos(alpha) / math.sin(theta + alpha), abs=0.02
    )
    *moves, last = env.expert_plan().actions
    for a in moves:
        obs, *_ = env.step(env.actions.index(a))
    assert env.would_succeed()
    cls, depth = decode(obs["rgb"])
    goal = GOAL_CATEGORIES.index(env.episode.goal) + 1
    assert (cls == goal).any() and depth[cls == goal].min() <= 1.0
    assert (cls == FLOOR).any() and (cls == STRUCTURE).any()
    env.close()


def test_an_unknown_observation_is_refused() -> None:
    with pytest.raises(DomainError, match="unknown observation 'depth'; allowed: rgb, semantic"):
        make_env("pybullet-houses", "val", resolution=32, observation="depth")


def test_an_oracle_trained_source_is_refused_unless_asked(tmp_path) -> None:
    """adapt, sweep and export refuse an agent pretrained on the oracle, in one line with exit 2; export
    takes it with --allow-oracle and labels it; adapt with --allow-oracle still cannot reach a domain without semantic frames."""
    from typer.testing import CliRunner

    from cli import app
    from transfer.runs.store import RunStore

    runner = CliRunner()
    db = tmp_path / "runs.db"
    result = runner.invoke(
        app, ["pretrain", "--preset", "smoke", "--set", "model.backbone=semantic_oracle", "--db", str(db)]
    )
    assert result.exit_code == 0, result.output
    (run,) = RunStore.open(db).list_runs("pretrain")
    refused = f"run {run['id']} was trained on privileged perception (backbone semantic_oracle, a diagnostic); pass --allow-oracle to use it anyway"
    for args in (
        ["adapt", "--from", run["id"], "--preset", "smoke"],
        ["sweep", "--from", run["id"], "--preset", "smoke", "--lrs", "1e-4", "--seeds", "0"],
        ["export", "--runs", run["summary"]["val_eval"]],
    ):
        result = runner.invoke(app, [*args, "--db", str(db)])
        assert result.exit_code == 2 and refused in result.stderr and result.stderr.count("\n") == 1, (
            args,
            result.output,
        )
    result = runner.invoke(
        app, ["adapt", "--from", run["id"], "--preset", "smoke", "--allow-oracle", "--db", str(db)]
    )
    # SAPIEN renders semantic frames too: the oracle's ceiling in the target domain
    assert result.exit_code == 0, result.output
    result = runner.invoke(
        app, ["export", "--runs", run["summary"]["val_eval"], "--allow-oracle", "--db", str(db)]
    )
    assert result.exit_code == 0 and "EmbCLIP-Codebook [semantic_oracle, privileged]" in result.stdout, (
        result.output
    )
    # nothing half-written by the refusals
    assert {r["status"] for r in RunStore.open(db).list_runs()} == {"finished"}
