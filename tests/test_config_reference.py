"""docs/config.md is generated from the config's field descriptions and must be current."""

from __future__ import annotations

from pathlib import Path

import pytest

from transfer.config import Config
from transfer.report.config_reference import reference

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.fast
def test_the_committed_config_reference_is_current() -> None:
    assert (ROOT / "docs" / "config.md").read_text() == reference(), "run `transfer config-reference --out docs/config.md`"


@pytest.mark.fast
def test_every_config_key_is_in_the_reference() -> None:
    text = reference()
    for section, field in Config.model_fields.items():
        tree = Config().model_dump()
        for key in (tree[section] or {}) if isinstance(tree[section], dict) else []:
            assert f"`{section}.{key}`" in text, f"{section}.{key}"
