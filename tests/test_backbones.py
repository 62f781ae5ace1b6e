"""Backbones: fixed random baseline, shapes at any resolution, real weight loading, one-line errors."""

from __future__ import annotations

import pathlib
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from transfer.config import ModelConfig
from transfer.learn.backbones import BackboneError, ResNet18, make_backbone


def _frames(n: int = 2, size: int = 32, seed: int = 0) -> torch.Tensor:
    return torch.rand(n, 3, size, size, generator=torch.Generator().manual_seed(seed))


def _params(m: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in m.parameters()]


def _torchvision_like_resnet(seed: int = 1) -> dict[str, torch.Tensor]:
    """A ResNet-18 state dict in torchvision's layout with non-default BN stats and an fc head."""
    torch.manual_seed(seed)
    net = ResNet18()
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):  # else eval-mode BN is near identity and hides bugs
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
    sd = {k: v.clone() for k, v in net.state_dict().items()}
    sd["fc.weight"], sd["fc.bias"] = torch.randn(1000, 512), torch.randn(1000)  # must be ignored
    return sd


def _error(cfg: ModelConfig) -> str:
    with pytest.raises(BackboneError) as info:
        make_backbone(cfg, 64)
    msg = str(info.value)
    assert "\n" not in msg
    return msg


def test_random_cnn_is_the_same_network_whatever_the_global_seed() -> None:
    torch.manual_seed(0)
    a = make_backbone(ModelConfig(backbone="random_cnn"), 32)
    torch.manual_seed(123)
    b = make_backbone(ModelConfig(backbone="random_cnn"), 32)
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)
    assert not a.trainable and not any(p.requires_grad for p in a.parameters())


def test_trained_cnn_follows_the_global_seed() -> None:
    torch.manual_seed(0)
    a = _params(make_backbone(ModelConfig(backbone="trained_cnn"), 32))
    torch.manual_seed(1)
    b = _params(make_backbone(ModelConfig(backbone="trained_cnn"), 32))
    torch.manual_seed(0)
    c = _params(make_backbone(ModelConfig(backbone="trained_cnn"), 32))
    assert not torch.equal(a[0], b[0])
    assert all(torch.equal(x, y) for x, y in zip(a, c, strict=True))
    net = make_backbone(ModelConfig(backbone="trained_cnn"), 32)
    assert net.trainable and all(p.requires_grad for p in net.parameters())


@pytest.mark.parametrize("size", [16, 45, 128])
def test_cnn_gives_a_7x7_map_at_any_resolution(size: int) -> None:
    net = make_backbone(ModelConfig(backbone="random_cnn"), size)
    assert net(_frames(size=size)).shape == (2, net.out_channels, 7, 7) == (2, 128, 7, 7)


def test_frozen_backbone_stays_in_eval_mode() -> None:
    net = make_backbone(ModelConfig(backbone="random_cnn"), 32)
    net.train()
    assert not net.training
    trained = make_backbone(ModelConfig(backbone="trained_cnn"), 32).train()
    assert trained.training


@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
def test_resnet18_loads_torchvision_state_dict(tmp_path: Path, suffix: str) -> None:
    sd = _torchvision_like_resnet()
    path = tmp_path / f"resnet18{suffix}"
    save_file(sd, str(path)) if suffix == ".safetensors" else torch.save(sd, path)
    net = make_backbone(ModelConfig(backbone="resnet18", backbone_weights=path), 64)
    ref = ResNet18()
    ref.load_state_dict({k: v for k, v in sd.items() if not k.startswith("fc.")})
    ref.eval()
    x = _frames(size=64)
    out = net(x)
    assert out.shape == (2, 512, 7, 7) and not net.training and not net.trainable
    assert torch.allclose(out, ref(x), atol=1e-6)
    torch.manual_seed(5)
    assert not torch.allclose(out, ResNet18().eval()(x), atol=1e-3)  # the file did change the weights
    assert not any(p.requires_grad for p in net.parameters())


def test_resnet18_wrong_shape_names_file_and_key(tmp_path: Path) -> None:
    sd = _torchvision_like_resnet()
    sd["layer2.0.conv1.weight"] = torch.zeros(128, 64, 5, 5)
    path = tmp_path / "bad-shapes.safetensors"
    save_file(sd, str(path))
    msg = _error(ModelConfig(backbone="resnet18", backbone_weights=path))
    assert "bad-shapes.safetensors" in msg and "layer2.0.conv1.weight" in msg


def test_resnet18_foreign_keys_rejected(tmp_path: Path) -> None:
    path = tmp_path / "other-net.pt"
    torch.save({"encoder.weight": torch.zeros(3, 3)}, path)
    msg = _error(ModelConfig(backbone="resnet18", backbone_weights=path))
    assert "other-net.pt" in msg and "keys" in msg


@pytest.mark.parametrize("name", ["garbage.pt", "garbage.safetensors", "garbage.pth"])
def test_garbage_file_rejected(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    path.write_bytes(b"not really weights at all" * 10)
    assert name in _error(ModelConfig(backbone="resnet18", backbone_weights=path))


class _Payload:
    """Unpickling this would create a file: the check that torch.load never runs it."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (pathlib.Path.touch, (self.marker,))


def test_pickle_with_custom_object_is_refused_not_run(tmp_path: Path) -> None:
    marker = tmp_path / "code-ran"
    path = tmp_path / "evil.pt"
    torch.save({"conv1.weight": torch.zeros(1), "x": _Payload(marker)}, path)
    msg = _error(ModelConfig(backbone="resnet18", backbone_weights=path))
    assert "evil.pt" in msg and "refused" in msg
    assert not marker.exists()


def test_missing_weights_say_how_to_get_them(tmp_path: Path) -> None:
    msg = _error(ModelConfig(backbone="resnet18", backbone_weights=tmp_path / "nope.pth"))
    assert "nope.pth" in msg and "not found" in msg and "resnet18-f37072fd.pth" in msg
    msg = _error(ModelConfig(backbone="resnet18"))
    assert "resnet18-f37072fd.pth" in msg and "model.backbone_weights" in msg


def test_unknown_suffix_rejected(tmp_path: Path) -> None:
    path = tmp_path / "weights.npz"
    path.write_bytes(b"x")
    msg = _error(ModelConfig(backbone="resnet18", backbone_weights=path))
    assert "weights.npz" in msg and ".safetensors" in msg


@pytest.mark.parametrize(
    ("backbone", "module", "extra"), [("clip_rn50", "open_clip", "clip"), ("dinov2_vits14", "timm", "dino")]
)
def test_optional_backbones_without_their_package(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, backbone: str, module: str, extra: str
) -> None:
    monkeypatch.setitem(sys.modules, module, None)  # import fails even where the extra is installed
    path = tmp_path / "w.safetensors"
    save_file({"a": torch.zeros(1)}, str(path))
    for weights in (None, path):
        msg = _error(ModelConfig(backbone=backbone, backbone_weights=weights))  # type: ignore[arg-type]
        assert f"pip install -e .[{extra}]" in msg and "weights" in msg
