"""Where a backbone's weights come from: the files that ship in the package, how a config names them,
and which backbones read a file at all."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

# Weights that ship in the package; each file's provenance (command, commit, frames) is in its metadata.
WEIGHTS_DIR = Path(__file__).parent.parent / "weights"
# The shipped seg_cnn weights (`transfer backbone` remakes them; see transfer/jobs/visual_pretraining.py).
SEG_CNN_WEIGHTS = WEIGHTS_DIR / "seg_cnn.safetensors"
# The shipped sem_cnn weights, the distilled oracle (`transfer backbone --kind sem_cnn` remakes them; transfer/jobs/distill.py).
SEM_CNN_WEIGHTS = WEIGHTS_DIR / "sem_cnn.safetensors"
# The file each pretrained-here backbone loads when a config names none.
DEFAULT_WEIGHTS: dict[str, Path] = {"sem_cnn": SEM_CNN_WEIGHTS, "seg_cnn": SEG_CNN_WEIGHTS}


# How a config names a shipped weights file, whatever the working directory or install.
PACKAGED_PREFIX = "transfer/weights/"


def packaged_name(path: Path | str) -> str | None:
    """The file name when a config's weights path is spelled `transfer/weights/NAME` (a file of the package); else None."""
    text = Path(path).as_posix()
    name = text.removeprefix(PACKAGED_PREFIX)
    return name if text.startswith(PACKAGED_PREFIX) and name and "/" not in name else None


def resolve_weights(path: Path | str) -> Path:
    """A weights path as a config names it: `transfer/weights/NAME` is always the package's own file
    (so a recipe file or a shipped config finds it from any directory, editable install or not, and
    never another checkout's copy); any other path is read as given."""
    name = packaged_name(path)
    return WEIGHTS_DIR / name if name is not None else Path(path)


def weights_file(backbone: str, weights: Path | str | None) -> Path:
    """The file a pretrained-here backbone (sem_cnn, seg_cnn) loads: the one a config names, else its default."""
    return resolve_weights(weights) if weights is not None else DEFAULT_WEIGHTS[backbone]


def other_weights(model: dict) -> str | None:
    """For labels: how a (JSON) model config names a weights file that is not its backbone's default
    (the file name's stem for a packaged file, else the path as given); None for the default, and for
    backbones that have no default (their weights are always named, and labelled by the backbone)."""
    weights, default = model.get("backbone_weights"), DEFAULT_WEIGHTS.get(model.get("backbone", ""))
    if (
        weights is None
        or default is None
        or weights_file(model["backbone"], weights).resolve() == default.resolve()
    ):
        return None
    return Path(weights).stem if packaged_name(weights) is not None else str(weights)


def shipped_weights(model: dict) -> bool:
    """May an agent on this (JSON) model config ship? Its backbone's default weights, or a packaged
    `transfer/weights/NAME.safetensors` file of a backbone made here, spelled so that it is found anywhere."""
    weights = model.get("backbone_weights")
    if weights is None:
        return True
    name = packaged_name(weights)
    return (
        model.get("backbone") in DEFAULT_WEIGHTS
        and name is not None
        and name.endswith(".safetensors")
        and resolve_weights(weights).is_file()
    )


BackboneName = Literal[
    "sem_cnn", "seg_cnn", "random_cnn", "trained_cnn", "resnet18", "clip_rn50", "dinov2_vits14", "efficientnet_lite0", "semantic_oracle"
]  # fmt: skip
# Backbones that load a weights file named by model.backbone_weights (the others build or ship their own).
WEIGHTS_READERS = ("sem_cnn", "seg_cnn", "resnet18", "clip_rn50", "dinov2_vits14")
# Backbones that read privileged frames rather than RGB ones (domains.semantic): diagnostics, never defaults.
ORACLE_BACKBONES: dict[str, str] = {"semantic_oracle": "semantic"}
