"""seg_cnn: per-cell category targets, segmentations agree with visibility, pretraining learns, weights load."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cli import app
from domains.registry import make_env
from domains.sim import count_pixels
from transfer.config import SEG_CNN_WEIGHTS, ModelConfig
from transfer.jobs import visual_pretraining as vp
from transfer.learn.backbones import BackboneError, SmallCNN, make_backbone, provenance

runner = CliRunner()


def test_cell_targets_are_the_fraction_of_each_cell_a_category_covers() -> None:
    ids = np.full((14, 14), -1, np.int32)
    ids[:2, :2] = 5  # object 5 (category 1) fills cell (0, 0)
    ids[2:4, 2:3] = 7  # object 7 (category 0) fills half of cell (1, 1)
    ids[12:, 12:] = 9  # object 9 is furniture: no category
    t = vp.cell_targets(ids, {5: 1, 7: 0}, 3)
    assert t.shape == (3, 7, 7)
    assert t[1, 0, 0] == 1.0 and t[0, 1, 1] == 0.5
    assert t.sum() == 1.5  # nothing else: not the furniture, not the empty pixels
    assert t[2].sum() == 0.0


def test_cell_targets_ignore_objects_with_ids_past_every_goal() -> None:
    ids = np.array([[0, 40], [40, -1]], np.int32)
    t = vp.cell_targets(ids, {0: 2}, 3, grid=1)
    assert np.allclose(t[:, 0, 0], [0.0, 0.0, 0.25])


def test_segmentation_agrees_with_visibility_in_the_houses() -> None:
    env = make_env("pybullet-houses", "val", resolution=32)
    env.reset(seed=3)
    ep, turn = env.episode, env.domain.motion.turn_deg
    ids = env.sim.segment(ep.pose, turn)
    res = env.domain.camera.visibility_resolution
    assert ids.shape == (res, res) and ids.dtype == np.int32
    # Counted independently from the renderer's raw body ids (visible() is count_pixels(segment())).
    bodies = np.asarray(env.sim._image(ep.pose, turn, res, segmentation=True)[1]).reshape(-1)
    raw = {
        env.sim._body_to_object[int(b)]: int(n)
        for b, n in zip(*np.unique(bodies, return_counts=True))
        if int(b) in env.sim._body_to_object
    }
    assert raw and count_pixels(ids) == raw
    objects = {o.id for o in env.scene.house.objects}
    assert set(np.unique(ids)) - {-1} <= objects
    env.close()


def test_collected_targets_match_the_frames_goal_views() -> None:
    data = vp.collect("pybullet-houses", "train", frames=24, resolution=32, seed=0, per_house=12)
    assert data.frames.shape == (24, 32, 32, 3) and data.targets.shape == (24, 16, 7, 7)
    assert (data.targets >= 0).all() and (
        data.targets.sum(1) <= 1.0 + 1e-6
    ).all()  # fractions of disjoint pixels
    assert data.targets.sum() > 0  # some goal category is in view somewhere
    assert len({f.tobytes() for f in data.frames}) > 12  # distinct views, not one pose repeated


def test_pretraining_lowers_the_loss_and_the_weights_load_as_seg_cnn(tmp_path: Path) -> None:
    data = vp.collect("pybullet-houses", "train", frames=96, resolution=32, seed=1, per_house=48)
    net, history = vp.train(data, epochs=6, lr=1e-3, batch=32, val=data)
    assert history[-1]["val_bce"] < history[0]["val_bce"]
    path = vp.save(net, tmp_path / "seg.safetensors", {"frames": 96})
    assert provenance(path) == {"frames": 96}
    loaded = make_backbone(ModelConfig(backbone="seg_cnn", backbone_weights=path), 32)
    assert not loaded.trainable and not any(p.requires_grad for p in loaded.parameters())
    x = torch.rand(2, 3, 32, 32)
    assert torch.equal(loaded(x), net(x))


def test_the_shipped_weights_load_and_say_where_they_came_from() -> None:
    net = make_backbone(ModelConfig(backbone="seg_cnn"), 64)
    assert isinstance(net, SmallCNN) and net(torch.rand(1, 3, 64, 64)).shape == (1, 128, 7, 7)
    meta = provenance(SEG_CNN_WEIGHTS)
    assert meta["domain"] == "pybullet-houses" and meta["split"] == "train" and meta["frames"] > 0


def test_a_missing_seg_cnn_file_says_how_to_make_it(tmp_path: Path) -> None:
    with pytest.raises(BackboneError, match=r"transfer backbone --kind seg_cnn --out") as info:
        make_backbone(ModelConfig(backbone="seg_cnn", backbone_weights=tmp_path / "none.safetensors"), 64)
    assert "\n" not in str(info.value)


def test_backbone_command_writes_loadable_weights(tmp_path: Path) -> None:
    out = tmp_path / "w.safetensors"
    r = runner.invoke(
        app,
        [
            "backbone",
            "--kind",
            "seg_cnn",
            "--out",
            str(out),
            "--frames",
            "32",
            "--val-frames",
            "8",
            "--epochs",
            "1",
            "--workers",
            "1",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "val precision" in r.output
    make_backbone(ModelConfig(backbone="seg_cnn", backbone_weights=out), 64)


def test_backbone_command_refuses_another_format_and_an_unknown_kind(tmp_path: Path) -> None:
    r = runner.invoke(app, ["backbone", "--out", str(tmp_path / "w.pt")])
    assert r.exit_code == 2 and "allowed: a path ending in .safetensors" in r.output
    assert not (tmp_path / "w.pt").exists()
    r = runner.invoke(app, ["backbone", "--kind", "clip", "--out", str(tmp_path / "w.safetensors")])
    assert r.exit_code == 2 and "unknown --kind 'clip'; allowed: sem_cnn, seg_cnn" in r.output
    assert not (tmp_path / "w.safetensors").exists()


def test_the_cli_default_is_the_shipped_file_each_backbone_loads() -> None:
    from transfer import api

    shipped = Path(vp.__file__).parents[1] / "weights"  # transfer/weights/, beside transfer/jobs/
    assert api.backbone_weights("seg_cnn") == shipped / "seg_cnn.safetensors" == SEG_CNN_WEIGHTS
    assert api.backbone_weights("sem_cnn") == shipped / "sem_cnn.safetensors"
    # the file is there and carries its provenance
    assert provenance(api.backbone_weights("seg_cnn"))["frames"] > 0


def test_seg_cnn_warns_when_frames_differ_from_the_ones_it_learnt() -> None:
    with pytest.warns(UserWarning, match="trained on 64 px frames, this run's are 32 px"):
        make_backbone(ModelConfig(backbone="seg_cnn"), 32)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_backbone(ModelConfig(backbone="seg_cnn"), 64)
