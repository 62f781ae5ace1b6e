"""docs/config.md, generated from the config's own field descriptions (transfer/config/schema.py), so the
reference cannot drift from the code: `transfer config-reference --out docs/config.md` writes it,
and a test checks the committed file is current."""

from __future__ import annotations

import json
import typing
from typing import Any

from pydantic import BaseModel

from transfer.config import PRESETS, Config

HEADER = """# Configuration reference

Generated from the field descriptions in `transfer/config/` by `transfer config-reference --out
docs/config.md`; a test fails when this file is not current. Set any key with `--set key=value`
(JSON values: `--set ppo.rollout_stages=[[32,0]]`, `--set model.backbone_weights=null`), or in a
`--config` file (TOML, JSON or YAML) whose tables are the sections below. Defaults are the
paper's recipe unless the description says otherwise; every deviation is labelled in tables.
"""


def _default(value: Any) -> str:
    if isinstance(value, BaseModel):
        return "(section)"
    text = json.dumps(value, default=str)
    return text if len(text) <= 60 else text[:57] + "..."


def _type(annotation: Any) -> str:
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) is typing.Literal:
        return " | ".join(str(a) for a in args)
    name = getattr(annotation, "__name__", None)
    return name if name and not args else str(annotation).replace("typing.", "").replace("pathlib.", "")


def _escape(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _model_of(annotation: Any) -> type[BaseModel] | None:
    for candidate in (annotation, *typing.get_args(annotation)):
        if isinstance(candidate, type) and issubclass(candidate, BaseModel):
            return candidate
    return None


def _section(prefix: str, model: type[BaseModel]) -> list[str]:
    """A table of `model`'s fields under `prefix`, then one table per nested section."""
    doc = (model.__doc__ or "").strip().splitlines()
    out = [f"## `{prefix}`", ""]
    if doc and model.__doc__ != BaseModel.__doc__:
        out += [doc[0], ""]
    out += ["| key | type | default | what it does |", "|---|---|---|---|"]
    nested = []
    for name, f in model.model_fields.items():
        sub = _model_of(f.annotation)
        if sub is not None:
            nested.append((f"{prefix}.{name}", sub))
            out.append(f"| `{prefix}.{name}` | section | | the `{prefix}.{name}` table below |")
            continue
        default = "required" if f.is_required() else _default(f.default)
        out.append(
            f"| `{prefix}.{name}` | {_escape(_type(f.annotation))} | `{_escape(default)}` | {_escape(f.description or '')} |"
        )
    out.append("")
    for sub_prefix, sub in nested:
        out += _section(sub_prefix, sub)
    return out


def reference() -> str:
    """The whole reference as markdown: one table per section, then the presets."""
    out = [HEADER]
    for section, field in Config.model_fields.items():
        model = _model_of(field.annotation)
        if model is not None:
            out += _section(section, model)
    out += ["## Presets", "", "What each `--preset` sets on top of the defaults:", ""]
    for name, tree in PRESETS.items():
        flat = [
            f"`{section}.{k}={json.dumps(v)}`" for section, values in tree.items() for k, v in values.items()
        ]
        out.append(f"- **{name}**: {', '.join(flat)}")
    out += [
        "",
        "`transfer pretrain --preset bench` also lays the learned recipe `transfer/recipes/bench.toml` under the preset (`--paper`: not).",
    ]
    return "\n".join(out) + "\n"
