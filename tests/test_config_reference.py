"""docs/config.md is generated from the config's field descriptions and must be current."""

from __future__ import annotations

from pathlib import Path

import pytest

from transfer.config import Config
from transfer.report.config_reference import reference

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.fast
def test_the_committed_config_reference_is_current() -> None:
    assert (ROOT / "docs" / "config.md").read_text() == reference(), (
        "run `transfer config-reference --out docs/config.md`"
    )


@pytest.mark.fast
def test_every_config_key_is_in_the_reference() -> None:
    text, tree = reference(), Config().model_dump()
    for section in Config.model_fields:
        for key in tree[section] or {}:
            assert f"`{section}.{key}`" in text, f"{section}.{key}"
