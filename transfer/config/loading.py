"""`load_config(preset, path, overrides)`: a preset, then a TOML/JSON/YAML file, then `key=value` overrides
(`ppo.lr=1e-4`), validated once at the end; any typo or out-of-range value fails here, at load time, with one
line naming the key and what is allowed. And the way back: the overrides that rebuild a stored config."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from transfer.config.files import read_tree
from transfer.config.presets import PRESETS
from transfer.config.schema import Config
from transfer.errors import UserError


def overrides_from_defaults(config: dict[str, Any]) -> list[str]:
    """The `key=value` overrides that turn the defaults into `config` (a resolved config's JSON
    dump), one per leaf that differs: `load_config(overrides=...)` rebuilds it exactly."""
    out: list[str] = []

    def walk(default: Any, value: Any, key: str) -> None:
        if isinstance(default, dict) and isinstance(value, dict):
            for k in value:
                walk(default.get(k), value[k], f"{key}.{k}" if key else k)
        elif value != default:
            # A string stays bare unless `_parse_value` would read it as something else ("true", "3").
            text = json.dumps(value)
            if isinstance(value, str):
                try:
                    json.loads(value)
                except json.JSONDecodeError:
                    text = value
            out.append(f"{key}={text}")

    walk(Config().model_dump(mode="json"), config, "")
    return out


def merge_trees(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        out[k] = merge_trees(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _parse_value(text: str) -> Any:
    """`3e-4` -> float, `true` -> bool, `[[32, 0]]` -> list; anything else stays a string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _set(tree: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node: Any = tree
    schema: Any = Config
    for i, key in enumerate(keys):
        fields = schema.model_fields if isinstance(schema, type) and issubclass(schema, BaseModel) else {}
        if key not in fields:
            where = ".".join(keys[:i]) or "the config"
            raise UserError(f"unknown config key {dotted!r}; allowed in {where}: {', '.join(fields)}")
        schema = fields[key].annotation
        if i == len(keys) - 1:
            node[key] = value
        else:
            node = node.setdefault(key, {})


def load_config(
    preset: str | None = None,
    path: Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    base: dict | None = None,
) -> Config:
    """Preset, then file, then `key=value` overrides, validated once at the end."""
    if preset is not None and preset not in PRESETS:
        raise UserError(f"unknown preset {preset!r}; allowed: {', '.join(PRESETS)}")
    # Deep copies: overrides write into the tree, never into PRESETS.
    tree: dict[str, Any] = copy.deepcopy(merge_trees(base or {}, PRESETS[preset] if preset else {}))
    if path is not None:
        tree = merge_trees(tree, read_tree(Path(path)))
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UserError(f"override {item!r} is not key=value (e.g. ppo.lr=1e-4)")
        _set(tree, key.strip(), _parse_value(value.strip()))
    try:
        return Config.model_validate(tree)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        # a whole-config check's input is the whole tree
        got = f" (got {first.get('input')!r})" if where else ""
        raise UserError(
            f"config{' ' + where if where else ''}: {first['msg'].removeprefix('Value error, ')}{got}"
        ) from None
