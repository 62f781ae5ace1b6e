"""Reading a config file (TOML, JSON, YAML) into a plain tree, with one line for what is wrong."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

from transfer.errors import UserError


def read_tree(path: Path) -> dict[str, Any]:
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise UserError(f"cannot read config {path}: {e.strerror}") from None
    try:
        if path.suffix == ".toml":
            return tomllib.loads(text)
        if path.suffix == ".json":
            return json.loads(text)
        if path.suffix in (".yaml", ".yml"):
            import yaml  # optional: only for YAML configs

            return yaml.safe_load(text) or {}
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"config {path} is malformed: {e}") from None
    except ImportError:
        raise UserError(
            f"config {path}: YAML needs PyYAML (pip install pyyaml); allowed without it: .toml, .json"
        ) from None
    raise UserError(f"config {path}: unknown format {path.suffix!r}; allowed: .toml, .json, .yaml")
