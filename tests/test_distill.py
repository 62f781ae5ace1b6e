"""sem_cnn, the distilled oracle: its pure parts, the command that makes it, and the provenance check on loading."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from cli import app
from transfer.config import ModelConfig
from transfer.jobs.distill import augment, distill_loss, oracle_targets
from transfer.learn.backbones import (
    BackboneError,
    SemanticOracle,
    SemCNN,
    make_backbone,
    provenance,
    tensors_sha256,
)

runner = CliRunner()


@pytest.fixture(scope="module")
def weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny sem_cnn made by the real command (real renders, a real fit)."""
    out = tmp_path_factory.mktemp("semcnn") / "sem.safetensors"
    result = runner.invoke(
        app,
        [
            "backbone",
            "--kind",
            "sem_cnn",
            "--out",
            str(out),
            "--frames",
            "96",
            "--val-frames",
            "32",
            "--epochs",
            "1",
            "--workers",
            "1",
            "--resolution",
            "32",
        ],
    )
    assert result.exit_code == 0, result.output
    return out


def test_the_command_writes_weights_with_their_provenance(weights: Path) -> None:
    meta = provenance(weights)
    assert (
        meta["backbone"] == "sem_cnn"
        and meta["frames"] == 96
        and meta["resolution"] == 32
        and meta["split"] == "train"
    )
    assert (
        meta["command"]
        == f"transfer backbone --kind sem_cnn --out {weights} --frames 96 --val-frames 32 --epochs 1 --resolution 32 --seed 0 --workers 1"
    )
    assert len(meta["commit"]) == 40 or meta["commit"] == "unknown"
    assert "val_goal_recall" in meta["history"][-1]
    net = make_backbone(ModelConfig(backbone="sem_cnn", backbone_weights=weights), 32)
    assert (
        isinstance(net, SemCNN) and not net.trainable and not any(p.requires_grad for p in net.parameters())
    )
    out = net(torch.rand(2, 3, 32, 32))
    assert out.shape == (2, 164, 7, 7)
    # the predicted class fractions are a distribution
    assert torch.allclose(out[:, :19].sum(1), torch.ones(2, 7, 7), atol=1e-5)


def _rewrite(src: Path, dst: Path, tensors: dict | None = None, meta: dict | None = None) -> Path:
    from safetensors.torch import load_file, save_file

    save_file(
        tensors or load_file(str(src)),
        str(dst),
        metadata=None if meta is None else {"transfer": json.dumps(meta)},
    )
    return dst


def test_a_tampered_or_unproven_file_is_refused_in_one_line(weights: Path, tmp_path: Path) -> None:
    from safetensors.torch import load_file

    sd = load_file(str(weights))
    meta = provenance(weights)
    sd_changed = {**sd, "head.2.bias": sd["head.2.bias"] + 1e-3}
    cases = {
        "no provenance": _rewrite(weights, tmp_path / "bare.safetensors"),
        "do not match the sha256": _rewrite(weights, tmp_path / "tampered.safetensors", sd_changed, meta),
        "made for backbone 'seg_cnn'": _rewrite(
            weights, tmp_path / "other.safetensors", sd, {**meta, "backbone": "seg_cnn"}
        ),
    }
    for fragment, path in cases.items():
        with pytest.raises(BackboneError, match=fragment) as e:
            make_backbone(ModelConfig(backbone="sem_cnn", backbone_weights=path), 32)
        assert "\n" not in str(e.value)
    with pytest.raises(BackboneError, match="made for 32 px frames, this run's are 64 px"):
        make_backbone(ModelConfig(backbone="sem_cnn", backbone_weights=weights), 64)
    result = runner.invoke(
        app,
        [
            "pretrain",
            "--preset",
            "smoke",
            "--set",
            "model.backbone=sem_cnn",
            "--set",
            f"model.backbone_weights={cases['do not match the sha256']}",
            "--set",
            "domain.resolution=32",
            "--db",
            str(tmp_path / "runs.db"),
        ],
    )
    assert (
        result.exit_code == 2
        and "do not match the sha256" in result.stderr
        and result.stderr.count("\n") == 1
    )


def test_the_hash_covers_names_shapes_and_bytes() -> None:
    a = {"w": torch.zeros(2, 3), "b": torch.ones(3)}
    assert tensors_sha256(a) == tensors_sha256({"b": torch.ones(3), "w": torch.zeros(2, 3)})  # order-free
    assert tensors_sha256(a) != tensors_sha256({"w": torch.zeros(3, 2), "b": torch.ones(3)})
    assert tensors_sha256(a) != tensors_sha256({"w2": torch.zeros(2, 3), "b": torch.ones(3)})
    assert tensors_sha256(a) != tensors_sha256({"w": torch.zeros(2, 3), "b": torch.ones(3).double()})


def test_augment_jitters_within_range_and_is_seeded() -> None:
    x = torch.rand(4, 3, 8, 8)
    a, b = (
        augment(x.clone(), torch.Generator().manual_seed(1)),
        augment(x.clone(), torch.Generator().manual_seed(1)),
    )
    assert torch.equal(a, b) and not torch.equal(a, x)
    assert a.min() >= 0 and a.max() <= 1


def test_the_targets_are_the_oracle_and_a_perfect_prediction_costs_least() -> None:
    from domains.semantic import SEMANTIC_MARK, STRUCTURE

    frame = torch.zeros(1, 14, 14, 3, dtype=torch.uint8)
    frame[..., 0], frame[..., 1], frame[..., 2] = STRUCTURE, 100, SEMANTIC_MARK
    frame[0, :, :2, 0] = 5
    t = oracle_targets(frame)
    assert torch.equal(t, SemanticOracle()(frame.permute(0, 3, 1, 2).float() / 255))
    good = torch.cat([torch.log(t[:, :19].clamp(min=1e-6)), torch.logit(t[:, 19:].clamp(1e-4, 1 - 1e-4))], 1)
    loss_good, _ = distill_loss(good, t)
    loss_bad, _ = distill_loss(torch.zeros_like(good), t)
    assert float(loss_good) < float(loss_bad)


def test_the_shipped_weights_load_by_name_with_their_provenance() -> None:
    from transfer.config import SEM_CNN_WEIGHTS

    meta = provenance(SEM_CNN_WEIGHTS)
    assert meta["backbone"] == "sem_cnn" and meta["split"] == "train" and meta["domain"] == "pybullet-houses"
    assert meta["command"].startswith("transfer backbone --kind sem_cnn") and meta["frames"] >= 30_000
    assert meta["history"][-1]["val_goal_precision"] > 0.85  # scored on val-split houses it never trained on
    net = make_backbone(ModelConfig(backbone="sem_cnn"), 64)  # the default path, checked against its sha256
    assert isinstance(net, SemCNN)
