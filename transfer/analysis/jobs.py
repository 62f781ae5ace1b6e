"""The representation analyses as jobs: load agents, collect one frame set, and probe, retrieve
neighbours, or draw Grad-CAM overlays (the paper's section 4.3 and its supplement).

Every agent reads the same frames with the same goals. Its goal row for a frame is found by the
goal's name, so an agent pretrained on the 16 pybullet-houses goals reads SAPIEN's 6 as it
would in a zero-shot evaluation. Each frame is read as an episode's first step (no previous
action, a zero GRU state), as the paper's frame-by-frame analyses do.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from matplotlib import colormaps

from domains.task import ACTIONS
from transfer.analysis.frames import DISTANCE_BINS, FrameSet, collect_frames
from transfer.analysis.nearest import agreement, choose_queries, nearest, nearest_euclidean
from transfer.analysis.probes import Kind, fit_probe, predict, score_probe
from transfer.analysis.xgradcam import xgradcam
from transfer.config import Config, is_oracle, paper_name
from transfer.errors import UserError
from transfer.io import atomic_write_bytes
from transfer.jobs.evaluation import check_goals_known, load_run_policy
from transfer.learn.policy import EmbCLIPPolicy
from transfer.report.pictures import frame_strip
from transfer.runs.refs import split_ref
from transfer.runs.shipped import resolve_shipped
from transfer.runs.store import RunStore

BATCH = 256
# The paper's Table 4 (accuracy / F1; one number where it gives one), EmbCLIP's E against EmbCLIP-Codebook's Ê.
PAPER_TABLE_4: dict[str, dict[str, str]] = {
    "object presence": {"EmbCLIP": "0.10 / 0.55", "EmbCLIP-Codebook": "0.05 / 0.29"},
    "goal presence": {"EmbCLIP": "0.36 / 0.53", "EmbCLIP-Codebook": "0.27 / 0.11"},
    "goal visibility": {"EmbCLIP": "0.87", "EmbCLIP-Codebook": "0.92"},
    "distance to goal": {"EmbCLIP": "0.29", "EmbCLIP-Codebook": "0.31"},
}
# What each task's F1 is (probes.py says why).
F1_OF: dict[Kind, str] = {
    "multilabel": "micro F1",
    "binary": "F1 of the positive class",
    "multiclass": "macro F1",
}


@dataclass(frozen=True)
class LoadedAgent:
    ref: str  # as the user named it: RUN, RUN:STEP or pretrained:NAME
    run: str
    step: int
    model: str  # the paper's name: EmbCLIP, EmbCLIP-Codebook, ...
    policy: EmbCLIPPolicy
    cfg: Config


def load_agents(store: RunStore, refs: list[str], domain: str) -> list[LoadedAgent]:
    """Each reference's policy at its checkpoint, in eval mode; one line if one is unknown or lacks the domain's goals."""
    if not refs:
        raise UserError(
            "no agents given; allowed: one or more of RUN, RUN:STEP or pretrained:NAME (comma list)"
        )
    agents = []
    for ref in refs:
        run, step_ref = split_ref(resolve_shipped(store, ref))
        policy, cfg, step = load_run_policy(store, run, step_ref or "latest")
        check_goals_known(policy, run, domain)
        if is_oracle(cfg):
            raise UserError(
                f"{ref} reads privileged semantic frames (backbone {cfg.model.backbone}); allowed: agents that read RGB frames"
            )
        agents.append(LoadedAgent(ref, run, step, paper_name(cfg.model.bottleneck), policy.eval(), cfg))
    sizes = sorted({a.cfg.domain.resolution for a in agents})
    if len(sizes) > 1:
        raise UserError(
            f"the agents read frames of {' and '.join(f'{r} px' for r in sizes)}; allowed: agents of one frame size, which read the same frames"
        )
    return agents


@torch.no_grad()
def embed(agent: LoadedAgent, frames: FrameSet) -> dict[str, np.ndarray]:
    """The agent's representations (`EmbCLIPPolicy.representations`) of every frame, float32 arrays."""
    policy = agent.policy
    rows = torch.tensor([policy.goal_names.index(g) for g in frames.goals])
    parts: dict[str, list[np.ndarray]] = {}
    for i in range(0, len(frames), BATCH):
        feats = policy.encode(torch.from_numpy(frames.frames[i : i + BATCH]))
        goal = rows[i : i + BATCH]
        found = policy.representations(feats, goal, torch.full_like(goal, policy.n_actions))
        for name, t in found.items():
            parts.setdefault(name, []).append(t.float().numpy())
    return {name: np.concatenate(p) for name, p in parts.items()}


def columns_of(agents: list[LoadedAgent]) -> list[tuple[str, LoadedAgent, str]]:
    """(column label, agent, representation) for every probed representation: the GRU's input of
    each agent (E for EmbCLIP, Ê for a codebook model) and E before the bottleneck where they differ."""
    cols = []
    for a in agents:
        own = "E" if a.cfg.model.bottleneck == "none" else "Ê"
        cols.append((f"{a.ref} {own}", a, "gru_input"))
        if a.cfg.model.bottleneck != "none":
            cols.append((f"{a.ref} E", a, "E"))
    return cols


def tasks(frames: FrameSet) -> list[tuple[str, Kind, np.ndarray, np.ndarray, int]]:
    """(name, kind, labels, frames it applies to, classes) of the paper's four tasks."""
    everywhere = np.ones(len(frames), dtype=bool)
    bins = frames.distance_bin()
    return [
        ("object presence", "multilabel", frames.objects, everywhere, 0),
        ("goal presence", "multilabel", frames.goal_presence, everywhere, 0),
        ("goal visibility", "binary", frames.visible, everywhere, 0),
        ("distance to goal", "multiclass", bins, bins >= 0, len(DISTANCE_BINS)),
    ]


def probe_agents(
    store: RunStore,
    refs: list[str],
    domain: str,
    split: str,
    n_frames: int,
    seed: int = 0,
    on_fit: Callable[[int, int], None] | None = None,
) -> dict:
    """`transfer probe`: the four linear probes of every column, fitted on half the frame set's houses and
    scored on the rest; `on_fit(done, total)` after each probe fitted (a progress bar's)."""
    agents = load_agents(store, refs, domain)
    frames = collect_frames(domain, split, n_frames, seed, agents[0].cfg.domain.resolution)
    fit = frames.fit_mask()
    if fit.all() or not fit.any():
        raise UserError(
            f"--frames {n_frames} came from one house only; allowed: more frames, so that fit and score houses differ"
        )
    embedded = {a.ref: embed(a, frames) for a in agents}
    rows = []
    todo, done = list(tasks(frames)), 0
    total = len(todo) * len(list(columns_of(agents)))
    for name, kind, labels, applies, classes in todo:
        fit_rows, score_rows = applies & fit, applies & ~fit
        y_all = np.asarray(labels)
        y = torch.from_numpy(y_all)
        cells: dict[str, dict | None] = {}
        for label, agent, rep in columns_of(agents):
            x = torch.from_numpy(embedded[agent.ref][rep])
            if (
                fit_rows.sum() < 2
                or score_rows.sum() < 2
                or (kind != "multiclass" and not y_all[fit_rows].any())
            ):
                cells[label] = None  # nothing to fit: the cell says so instead of a number
                continue
            probe = fit_probe(x[fit_rows], y[fit_rows], kind, classes, seed)
            score = score_probe(predict(probe, x[score_rows], kind), y_all[score_rows], kind, classes, seed)
            cells[label] = asdict(score)
            done += 1
            if on_fit:
                on_fit(done, total)
        rows.append(
            {
                "task": name,
                "kind": kind,
                "f1": F1_OF[kind],
                "fit_frames": int(fit_rows.sum()),
                "scored_frames": int(score_rows.sum()),
                "cells": cells,
            }
        )
    return {
        "domain": domain,
        "split": split,
        "frames": len(frames),
        "houses": {
            "fit": len(set(frames.houses[fit].tolist())),
            "scored": len(set(frames.houses[~fit].tolist())),
        },
        "seed": seed,
        "categories": list(frames.categories),
        "goal_set": list(frames.goal_set),
        "label_rates": {
            "goal visibility": float(frames.visible.mean()),
            "goal within 5 m": float((frames.distance_bin() >= 0).mean()),
        },
        "agents": [{"ref": a.ref, "run": a.run, "step": a.step, "model": a.model} for a in agents],
        "columns": [label for label, _, _ in columns_of(agents)],
        "rows": rows,
        "paper": PAPER_TABLE_4,
    }


def _cell(score: dict | None, kind: str, latex: bool = False) -> str:
    if score is None:
        return "n/a"
    acc, f1 = score["accuracy"], score["f1"]
    (alo, ahi), (flo, fhi) = score["accuracy_ci"], score["f1_ci"]
    dash = "--" if latex else "–"
    return f"{acc:.2f} [{alo:.2f}{dash}{ahi:.2f}] / {f1:.2f} [{flo:.2f}{dash}{fhi:.2f}]"


def probe_markdown(result: dict) -> str:
    cols = result["columns"]
    head = ["probe (accuracy / F1, 95% CI over scored frames)", *cols, "paper: EmbCLIP", "paper: +Codebook"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in result["rows"]:
        paper = result["paper"][row["task"]]
        cells = [_cell(row["cells"][c], row["kind"]) for c in cols]
        lines.append(
            f"| {row['task']} ({row['f1']}; {row['scored_frames']} frames) | "
            + " | ".join([*cells, paper["EmbCLIP"], paper["EmbCLIP-Codebook"]])
            + " |"
        )
    agents = "; ".join(
        f"{a['ref']} = {a['model']}, run {a['run']} at step {a['step']}" for a in result["agents"]
    )
    lines += [
        "",
        f"{result['domain']} {result['split']}, {result['frames']} frames from {result['houses']['fit']} fitting and "
        f"{result['houses']['scored']} scored houses, seed {result['seed']}. {agents}. The paper's numbers are ProcTHOR's "
        "(125 object categories), for reference, not a pairing.",
    ]
    return "\n".join(lines) + "\n"


def probe_latex(result: dict) -> str:
    cols = result["columns"]
    esc = lambda s: s.replace("_", r"\_").replace("Ê", r"$\hat{E}$").replace("%", r"\%")
    lines = [
        r"\begin{tabular}{l" + "c" * (len(cols) + 2) + "}",
        r"\toprule",
        " & ".join(["Probe", *map(esc, cols), "Paper EmbCLIP", "Paper +Codebook"]) + r" \\",
        r"\midrule",
    ]
    for row in result["rows"]:
        paper = result["paper"][row["task"]]
        lines.append(
            " & ".join(
                [
                    row["task"],
                    *(_cell(row["cells"][c], row["kind"], latex=True) for c in cols),
                    paper["EmbCLIP"],
                    paper["EmbCLIP-Codebook"],
                ]
            )
            + r" \\"
        )
    return "\n".join([*lines, r"\bottomrule", r"\end{tabular}"]) + "\n"


def write_probe_table(result: dict, out: Path) -> list[Path]:
    """probe.md, probe.tex and probe.json under `out`, each written whole or not at all."""
    return [
        atomic_write_bytes(out / "probe.md", probe_markdown(result).encode()),
        atomic_write_bytes(out / "probe.tex", probe_latex(result).encode()),
        atomic_write_bytes(out / "probe.json", (json.dumps(result, indent=1) + "\n").encode()),
    ]


def _tag(agent: LoadedAgent) -> str:
    """A caption's short agent tag: the default font has no Ê, and a grid's tiles are 128 px wide."""
    return "E#" if agent.cfg.model.bottleneck == "none" else "CB#"


def _in_view(frames: FrameSet) -> np.ndarray:
    """(N,) whether each frame's own goal shows in it."""
    return frames.goal_presence[np.arange(len(frames)), [frames.goal_set.index(g) for g in frames.goals]]


def _distinct(frames: FrameSet) -> np.ndarray:
    """(N,) True at the first of identical frames (a blocked move repeats a view): queries are drawn from these."""
    seen: set[bytes] = set()
    first = []
    for f in frames.frames:
        key = f.tobytes()
        first.append(key not in seen)
        seen.add(key)
    return np.array(first)


def _caption(frames: FrameSet, i: int, tag: str) -> str:
    seen = "seen" if frames.goal_presence[i, frames.goal_set.index(frames.goals[i])] else "unseen"
    return f"{tag} {frames.goals[i]} {seen} {frames.distance[i]:.1f}m"


AGREEMENT_QUERIES = 1000  # queries the agreement statistics average over (all distinct frames if fewer)


def neighbour_agreement(
    frames: FrameSet, distinct: np.ndarray, embedded: dict[str, np.ndarray], k: int, seed: int
) -> dict[str, float]:
    """How often a frame's k nearest neighbours (other distinct frames) share its goal category, whether that
    goal shows, its distance bin (-1: 5 m or more) and its house: task cues against scene identity.
    `distinct`: the indices of the first of each set of identical frames."""
    rng = np.random.default_rng(seed)
    queries = np.sort(rng.choice(distinct, min(AGREEMENT_QUERIES, len(distinct)), replace=False))
    pool = embedded["gru_input"][distinct]
    found = distinct[nearest(pool, embedded["gru_input"][queries], k + 1)]
    # Drop each query itself (its own row is first among exact matches), keeping k others.
    others = np.array([[j for j in row if j != q][:k] for q, row in zip(queries, found)])
    return {name: agreement(others, queries, y) for name, y in _shared_labels(frames).items()}


def _shared_labels(frames: FrameSet) -> dict[str, np.ndarray]:
    """What neighbours may share: task cues (the goal, whether it shows, how far) and scene identity (the house)."""
    return {
        "same goal": np.array(frames.goals),
        "same goal-in-view": _in_view(frames),
        "same distance bin": frames.distance_bin(),
        "same house": frames.houses,
    }


def neighbour_grids(
    store: RunStore,
    refs: list[str],
    domain: str,
    split: str,
    n_frames: int,
    queries: int,
    k: int,
    seed: int,
    out: Path,
) -> list[Path]:
    """`transfer neighbours`: neighbours.png (each query, then its k neighbours in each agent's GRU input),
    neighbours.json (how often neighbours share the query's goal, goal-in-view, distance bin and house,
    over up to 1000 queries) and, for each codebook agent, codes-REF.png (the most used codes' nearest
    frames in the compact space)."""
    if k < 1 or queries < 1:
        raise UserError(f"--k {k} and --queries {queries} must be at least 1")
    agents = load_agents(store, refs, domain)
    frames = collect_frames(domain, split, n_frames, seed, agents[0].cfg.domain.resolution)
    embedded = {a.ref: embed(a, frames) for a in agents}
    distinct = np.flatnonzero(_distinct(frames))
    chosen = distinct[choose_queries(_in_view(frames)[distinct], queries, seed)]
    tiles, labels = [], []
    for q in chosen:
        tiles.append(frames.frames[q])
        labels.append(_caption(frames, q, "query"))
        for a in agents:
            pool = embedded[a.ref]["gru_input"][distinct]  # repeats of one view would fill a row with copies
            found = distinct[nearest(pool, embedded[a.ref]["gru_input"][q : q + 1], k + 1)[0]]
            for rank, j in enumerate([j for j in found if j != q][:k]):
                tiles.append(frames.frames[j])
                labels.append(_caption(frames, j, f"{_tag(a)}{rank + 1}"))
    written = [
        frame_strip(tiles, out / "neighbours.png", columns=1 + k * len(agents), scale=2, labels=labels)
    ]
    stats = {
        "domain": domain,
        "split": split,
        "frames": len(frames),
        "k": k,
        "seed": seed,
        "agreement": {
            f"{a.ref} ({a.model})": neighbour_agreement(frames, distinct, embedded[a.ref], k, seed)
            for a in agents
        },
        # What a neighbour drawn at random would share: each label's chance agreement.
        "chance": {
            name: float(sum((y == v).mean() ** 2 for v in np.unique(y)))
            for name, y in _shared_labels(frames).items()
        },
    }
    written.append(atomic_write_bytes(out / "neighbours.json", (json.dumps(stats, indent=1) + "\n").encode()))
    for a in agents:
        if "mix" not in embedded[a.ref]:
            continue
        codes = a.policy.codes.detach().numpy()
        top = np.argsort(-embedded[a.ref]["probs"].mean(0))[:9]  # the nine codes most used over the frame set
        near = distinct[nearest_euclidean(embedded[a.ref]["mix"][distinct], codes[top], k)]
        code_tiles = [frames.frames[j] for row in near for j in row]
        code_labels = [_caption(frames, j, f"code {c}") for c, row in zip(top, near) for j in row]
        name = a.ref.replace(":", "-").replace("/", "-")
        written.append(
            frame_strip(code_tiles, out / f"codes-{name}.png", columns=k, scale=2, labels=code_labels)
        )
    return written


def overlay(frame: np.ndarray, cam: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    """A frame (R, R, 3) uint8 with a [0, 1] map (R, R) blended over it in the jet colour map."""
    heat = colormaps["jet"](cam)[..., :3] * 255
    return (frame * (1 - alpha) + heat * alpha).clip(0, 255).astype(np.uint8)


def action_maps(agent: LoadedAgent, frames: np.ndarray, goals: list[str]) -> tuple[np.ndarray, list[str]]:
    """XGradCAM maps (N, R, R) on the last convolution that produces E (the combiner's), each frame's
    target the logit of the action the agent would choose there (its most likely one), and those actions."""
    policy = agent.policy
    feats = policy.encode(torch.from_numpy(frames))  # the frozen backbone: its features are an input here
    goal = torch.tensor([policy.goal_names.index(g) for g in goals])
    prev = torch.full_like(goal, policy.n_actions)
    hidden, masks = policy.initial_hidden(len(goal)), torch.zeros(len(goal))
    with torch.no_grad():
        chosen = policy.act(feats, goal, prev, hidden, masks).logits.argmax(-1)

    def score(f: torch.Tensor) -> torch.Tensor:
        return policy.act(f, goal, prev, hidden, masks).logits.gather(1, chosen[:, None])[:, 0]

    cams = xgradcam(score, policy.combiner[-1], feats, size=frames.shape[1:3])
    return cams.numpy(), [ACTIONS[int(a)] for a in chosen]


def gradcam_overlays(
    store: RunStore, refs: list[str], domain: str, split: str, count: int, seed: int, out: Path
) -> Path:
    """`transfer gradcam`: gradcam.png, a row a frame: the frame, then each agent's overlay, on the same
    frames (half with the goal in view, chosen by `seed`)."""
    if count < 1:
        raise UserError(f"--frames {count} must be at least 1")
    agents = load_agents(store, refs, domain)
    frames = collect_frames(domain, split, max(count * 8, 64), seed, agents[0].cfg.domain.resolution)
    distinct = np.flatnonzero(_distinct(frames))
    chosen = distinct[choose_queries(_in_view(frames)[distinct], count, seed)]
    picked, goals = frames.frames[chosen], [frames.goals[i] for i in chosen]
    maps = {a.ref: action_maps(a, picked, goals) for a in agents}
    tiles, labels = [], []
    for row, i in enumerate(chosen):
        tiles.append(picked[row])
        labels.append(_caption(frames, i, "goal"))
        for a in agents:
            cams, actions = maps[a.ref]
            tiles.append(overlay(picked[row], cams[row]))
            labels.append(f"{a.model}: {actions[row]}")
    return frame_strip(tiles, out / "gradcam.png", columns=1 + len(agents), scale=3, labels=labels)
