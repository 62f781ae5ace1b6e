"""The domain diff printed before adaptation: what changes between source and target, and whether
the agent can be carried across it.

Domains are described as plain nested dicts (goals, actions, camera, motion, reward), so this
module knows nothing of simulators; `transfer` builds the descriptions.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

Status = Literal["same", "changed", "mapped", "error"]
# Differences the pretrained network cannot absorb: its input size is fixed by the backbone.
_FATAL = {"camera.resolution"}


@dataclass(frozen=True)
class DiffLine:
    aspect: str  # dotted key, e.g. "camera.vfov_deg"
    source: Any
    target: Any
    status: Status
    note: str = ""


def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, Mapping) else {f"{prefix}{k}": v})
    return out


def domain_diff(source: Mapping[str, Any], target: Mapping[str, Any]) -> list[DiffLine]:
    """One line per aspect; goals and actions are compared as name sets (mapped by name)."""
    lines = []
    src_goals, tgt_goals = list(source["goals"]), list(target["goals"])
    kept = [g for g in tgt_goals if g in src_goals]
    unknown = [g for g in tgt_goals if g not in src_goals]
    dropped = [g for g in src_goals if g not in tgt_goals]
    note = f"kept {len(kept)}: {', '.join(kept)}; dropped {len(dropped)}: {', '.join(dropped) or '-'}"
    lines.append(
        DiffLine(
            "goals",
            len(src_goals),
            len(tgt_goals),
            "error" if unknown else "same" if not dropped else "mapped",
            f"unknown to the agent: {', '.join(unknown)}" if unknown else note,
        )
    )
    src_a, tgt_a = list(source["actions"]), list(target["actions"])
    ok = sorted(src_a) == sorted(tgt_a)
    lines.append(
        DiffLine(
            "actions",
            ", ".join(src_a),
            ", ".join(tgt_a),
            ("same" if src_a == tgt_a else "mapped") if ok else "error",
            "" if ok else "action names differ",
        )
    )
    flat_s, flat_t = (
        _flat({k: v for k, v in source.items() if k not in ("goals", "actions")}),
        _flat({k: v for k, v in target.items() if k not in ("goals", "actions")}),
    )
    for key in sorted(set(flat_s) | set(flat_t)):
        a, b = flat_s.get(key), flat_t.get(key)
        status: Status = (
            "same" if a == b else "error" if key in _FATAL or a is None or b is None else "changed"
        )
        lines.append(
            DiffLine(
                key,
                a,
                b,
                status,
                "the network's input size is fixed" if status == "error" and key in _FATAL else "",
            )
        )
    return lines


def errors(lines: list[DiffLine]) -> list[DiffLine]:
    return [line for line in lines if line.status == "error"]


def format_diff(lines: list[DiffLine]) -> str:
    width = max(len(line.aspect) for line in lines)
    rows = [f"{'aspect':<{width}}  {'source':>22}  {'target':>22}  status"]
    for line in lines:
        rows.append(
            f"{line.aspect:<{width}}  {str(line.source):>22}  {str(line.target):>22}  {line.status}{'  (' + line.note + ')' if line.note else ''}"
        )
    return "\n".join(rows)
