"""The comparison table a researcher pastes into a paper: one row per (benchmark, fine-tuned
parts, model), columns SR, EL, SPL, SEL, invalid-action % and curvature, each a mean with a
hierarchical-bootstrap 95% interval, plus n (episodes), seeds and the chosen learning rate.

build_table computes every number once, into a Table whose cells already hold the rounded
strings; each format only lays those strings out, so markdown, csv, LaTeX and JSON cannot
disagree. Pure functions: no files, no database.
"""

from __future__ import annotations

import csv
import html
import io
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from domains import metrics
from domains.metrics import EpisodeRecord
from transfer.config import MODELS, paper_name

NO_LR = "—"  # shown for a row that was not trained (zero-shot), instead of a learning rate
LABELS = ("Benchmark", "Fine-tuned", "Model", "LR")
_CHUNK = 1 << 22  # bootstrap draws held at once: bounds memory for rows with many episodes


@dataclass(frozen=True)
class EpisodeScore:
    """One evaluated episode, reduced to what the table's columns need."""

    episode: int  # index in the split's fixed episode manifest (pairs episodes across agents)
    success: bool
    length: int  # EL: actions taken
    spl: float  # per-episode S_i * l_i / max(l_i, p_i), in [0, 1]
    sel: float  # per-episode S_i * w_i / max(w_i, e_i), in [0, 1]
    invalid: int  # invalid actions in the episode
    curvature: float  # mean |k| of the path
    goal: str = ""  # the episode's goal category (what `split_by_goal` groups on; "" when unknown)

    def __post_init__(self) -> None:
        # A bad score would be averaged silently into a published number: stop it here.
        problem = _score_problem(self)
        if problem:
            raise ValueError(f"EpisodeScore(episode={self.episode}): {problem}")


def _score_problem(s: EpisodeScore) -> str | None:
    if s.length < 0:
        return f"length={s.length} is negative"
    if not 0 <= s.invalid <= s.length:
        return f"invalid={s.invalid} not in [0, length={s.length}]"
    for name, value in (("spl", s.spl), ("sel", s.sel)):
        if not 0.0 <= value <= 1.0:  # also rejects NaN
            return f"{name}={value} not in [0, 1]"
        if value > 0 and not s.success:
            return f"{name}={value} > 0 for a failed episode (S_i = 0)"
    if not (math.isfinite(s.curvature) and s.curvature >= 0):
        return f"curvature={s.curvature} is not a finite mean |k| >= 0"
    return None


@dataclass(frozen=True)
class AgentKey:
    """What a row's model is, as fields: the paper's name, and how it was pretrained where not the paper's way.

    Rows are grouped, paired (EmbCLIP-Codebook with its EmbCLIP twin) and printed by these fields; the
    full `label` is what CSV and JSON print, and it is what rows of different recipes never share."""

    model: str  # the paper's name, e.g. "EmbCLIP-Codebook"
    recipe: str = ""  # e.g. "[sem_cnn] + DAgger {lr=0.001, ...}"; empty: the paper's own
    # An agent on privileged perception (a diagnostic) says so in its printed cell, never only in a
    # footnote: its backbone's bracket, e.g. "[semantic_oracle, privileged]".
    privileged: str = ""

    @property
    def name(self) -> str:
        """What a printed table's model cell says: the paper's name, and a privileged agent's bracket."""
        return f"{self.model} {self.privileged}" if self.privileged else self.model

    @property
    def label(self) -> str:
        return " ".join(part for part in (self.model, self.privileged, self.recipe) if part)

    def twin(self, model: str) -> AgentKey:
        """The same recipe on another model (EmbCLIP-Codebook's EmbCLIP twin)."""
        return AgentKey(model, self.recipe, self.privileged)

    @classmethod
    def parse(cls, label: str) -> AgentKey:
        """A label written as text back into its fields: for the one place labels are stored as text,
        a shipped agent's provenance (`model`). Paper names are tried longest first, as one may prefix
        another ("EmbCLIP" and "EmbCLIP-Codebook")."""
        for name in _PAPER_NAMES:
            if label == name or label.startswith(name + " "):
                rest = label[len(name) :].strip()
                if rest.startswith("[") and rest[: rest.index("]") + 1].endswith(", privileged]"):
                    bracket = rest[: rest.index("]") + 1]
                    return cls(name, rest[len(bracket) :].strip(), bracket)
                return cls(name, rest)
        return cls(label)  # a name of no model here: all of it is the name, as it was written


# longest first: a name may prefix another
_PAPER_NAMES = sorted((name for _, name in MODELS.values()), key=len, reverse=True)


@dataclass(frozen=True)
class TableRow:
    """One line of the table: an agent evaluated on a benchmark over one or more seeds."""

    benchmark: str  # e.g. "sapien-scenes"
    finetuned: str  # e.g. "Adaptation Module"
    agent: AgentKey
    lr: float | None  # best learning rate chosen for this row (None for zero-shot)
    scores: dict[int, list[EpisodeScore]]  # seed -> that seed's episodes (non-empty)

    @property
    def model(self) -> str:
        return self.agent.label


@dataclass(frozen=True)
class Column:
    """A metric column. Its statistic is sum(numerator) / sum(denominator) over pooled
    episodes: a plain mean has denominator "episodes"; invalid % pools actions instead."""

    key: str  # key in summarize_row's dict and in the JSON
    header: str  # markdown / csv header
    latex: str  # LaTeX header, already LaTeX source
    higher_is_better: bool  # which way "best" (bold) points
    numerator: str  # a name in _FEATURES
    denominator: str  # a name in _FEATURES
    scale: float  # display units = statistic * scale (100 for percentages)
    decimals: int  # decimals shown


# Per-episode quantities summed by the bootstrap; "episodes" is 1 per episode (the count).
_FEATURES = ("success", "length", "spl", "sel", "invalid", "curvature", "episodes")

COLUMNS: tuple[Column, ...] = (
    Column("sr", "SR", r"SR $\uparrow$", True, "success", "episodes", 100.0, 1),
    Column("el", "EL", r"EL $\downarrow$", False, "length", "episodes", 1.0, 1),
    Column("spl", "SPL", r"SPL $\uparrow$", True, "spl", "episodes", 100.0, 1),
    Column("sel", "SEL", r"SEL $\uparrow$", True, "sel", "episodes", 100.0, 1),
    # Pooled like domains.metrics.invalid_action_pct: long episodes weigh by their actions.
    Column("invalid_pct", "Invalid %", r"Invalid \% $\downarrow$", False, "invalid", "length", 100.0, 1),
    Column("curvature", "Curvature", r"Curvature $\downarrow$", False, "curvature", "episodes", 1.0, 3),
)


@dataclass(frozen=True)
class Stat:
    """A column's value for one row, in display units: the mean and its 95% interval."""

    mean: float
    lo: float
    hi: float


@dataclass(frozen=True)
class Cell:
    """A Stat plus the rounded strings every format prints, and whether it is the best."""

    stat: Stat
    mean: str
    lo: str
    hi: str
    best: bool  # best (rounded) mean of its column within its benchmark


@dataclass(frozen=True)
class RowSummary:
    """A TableRow after summarising: labels, counts and one Cell per column key."""

    benchmark: str
    finetuned: str
    agent: AgentKey
    lr: float | None
    lr_text: str  # e.g. "3e-4", or NO_LR
    episodes: int  # n: all episodes over all seeds
    seeds: int
    cells: dict[str, Cell]  # Column.key -> Cell

    @property
    def model(self) -> str:
        return self.agent.label


@dataclass(frozen=True)
class Difference:
    """The paired difference of two rows of one benchmark and fine-tuned part: `model` minus `baseline`."""

    benchmark: str
    finetuned: str
    model_key: AgentKey
    baseline_key: AgentKey
    episodes: int  # pairs of episodes
    cells: dict[str, Cell]  # Column.key -> Cell (best is always False)

    @property
    def model(self) -> str:
        return self.model_key.label

    @property
    def baseline(self) -> str:
        return self.baseline_key.label


@dataclass(frozen=True)
class Table:
    """Everything a format needs, computed once by build_table."""

    columns: tuple[Column, ...]
    rows: tuple[RowSummary, ...]
    resamples: int  # bootstrap resamples behind every interval
    seed: int  # the bootstrap's generator seed, so the table can be reproduced
    differences: tuple[Difference, ...] = ()  # codebook minus baseline, where both rows are paired


def split_by_goal(rows: Sequence[TableRow]) -> list[TableRow]:
    """Each row cut into one row per goal category, its benchmark named "BENCHMARK: GOAL".

    Every format, the bold and the paired differences then work per goal unchanged: rows scored
    on one manifest hold the same episodes of each goal, so they still pair. A seed that drew no
    episode of a goal has no entry in that goal's row. Goals in alphabetical order, rows of one
    goal in the input's order."""
    goals = sorted({e.goal for r in rows for eps in r.scores.values() for e in eps})
    if "" in goals:
        raise ValueError("split_by_goal: some episodes carry no goal category")
    out = []
    for goal in goals:
        for r in rows:
            scores = {
                seed: kept for seed, eps in r.scores.items() if (kept := [e for e in eps if e.goal == goal])
            }
            if scores:
                out.append(TableRow(f"{r.benchmark}: {goal}", r.finetuned, r.agent, r.lr, scores))
    return out


# --- statistics --------------------------------------------------------------------------------


def _label(row: TableRow) -> str:
    return f"{row.benchmark} / {row.finetuned} / {row.model}"


def _features(episodes: Sequence[EpisodeScore]) -> np.ndarray:
    """(n, F) matrix of _FEATURES, one line per episode."""
    return np.array(
        [[e.success, e.length, e.spl, e.sel, e.invalid, e.curvature, 1.0] for e in episodes],
        dtype=float,
    )


def _per_seed_features(row: TableRow) -> list[np.ndarray]:
    """Each seed's (n_s, F) features, seeds and episodes sorted so input order cannot matter."""
    if not row.scores:
        raise ValueError(f"row {_label(row)}: no scores (needs at least one seed with episodes)")
    out = []
    for seed in sorted(row.scores):
        episodes = row.scores[seed]
        if not episodes:
            raise ValueError(f"row {_label(row)}: seed {seed} has no episodes")
        ids = [e.episode for e in episodes]
        if len(set(ids)) != len(ids):
            dup = next(i for i in ids if ids.count(i) > 1)
            raise ValueError(f"row {_label(row)}: seed {seed} lists episode {dup} more than once")
        out.append(_features(sorted(episodes, key=lambda e: e.episode)))
    return out


def _ratio(totals: np.ndarray, col: Column) -> np.ndarray:
    """The column statistic from summed features (last axis), in display units; 0 if no
    denominator (e.g. no actions at all), as domains.metrics.invalid_action_pct does."""
    num = totals[..., _FEATURES.index(col.numerator)]
    den = totals[..., _FEATURES.index(col.denominator)]
    return np.divide(num, den, out=np.zeros_like(num), where=den > 0) * col.scale


def _episode_sums(x: np.ndarray, m: int, rng: np.random.Generator) -> np.ndarray:
    """(m, F) sums of m independent with-replacement resamples of the n episodes in x."""
    n = len(x)
    out = np.empty((m, x.shape[1]))
    step = max(1, _CHUNK // n)
    for start in range(0, m, step):
        k = min(step, m - start)
        draws = rng.integers(0, n, size=(k, n))  # (k, n) episode indices
        # Counts per (resample, episode), then one matmul: cheaper than gathering (k, n, F).
        flat = (draws + n * np.arange(k)[:, None]).ravel()
        counts = np.bincount(flat, minlength=k * n).reshape(k, n)
        out[start : start + k] = counts @ x
    return out


def _bootstrap_totals(per_seed: list[np.ndarray], resamples: int, rng: np.random.Generator) -> np.ndarray:
    """(resamples, F) pooled feature sums. Each resample draws seeds with replacement, then
    each drawn seed's episodes with replacement: seed-to-seed variation (training noise) widens
    the interval, not just episode noise. With one seed this is an episode bootstrap."""
    n_seeds = len(per_seed)
    picks = rng.integers(0, n_seeds, size=(resamples, n_seeds))  # (R, S): seed in each slot
    slot_sums = np.zeros((resamples, n_seeds, per_seed[0].shape[1]))  # (R, S, F)
    for s, x in enumerate(per_seed):
        slots = picks == s
        slot_sums[slots] = _episode_sums(x, int(slots.sum()), rng)
    return slot_sums.sum(axis=1)


def summarize_row(row: TableRow, resamples: int = 2000, seed: int = 0) -> dict[str, Stat]:
    """Column key -> Stat (mean over all episodes, 95% percentile interval), display units.

    The generator is seeded per row, so a row's interval does not depend on the other rows.
    """
    if resamples < 1:
        raise ValueError(f"summarize_row: resamples={resamples} must be >= 1")
    per_seed = _per_seed_features(row)
    full = np.concatenate(per_seed).sum(axis=0)  # (F,)
    boot = _bootstrap_totals(per_seed, resamples, np.random.default_rng(seed))  # (R, F)
    out = {}
    for col in COLUMNS:
        lo, hi = np.percentile(_ratio(boot, col), [2.5, 97.5])
        out[col.key] = Stat(float(_ratio(full, col)), float(lo), float(hi))
    return out


def _episode_ids(row: TableRow) -> dict[int, list[int]]:
    """Seed -> the manifest episodes it was scored on, sorted."""
    return {seed: sorted(e.episode for e in episodes) for seed, episodes in row.scores.items()}


def _paired_features(a: TableRow, b: TableRow) -> list[np.ndarray]:
    """Each seed's (n_s, 2F) features of a then b, side by side on the same manifest episodes."""
    if sorted(a.scores) != sorted(b.scores):
        raise ValueError(
            f"paired difference: {_label(a)} has seeds {sorted(a.scores)}, {_label(b)} has {sorted(b.scores)}; pair rows with the same seeds"
        )
    ids_a, ids_b = _episode_ids(a), _episode_ids(b)
    for seed in sorted(a.scores):
        if ids_a[seed] != ids_b[seed]:
            raise ValueError(
                f"paired difference: seed {seed} was scored on other episodes in {_label(a)} and {_label(b)}; pair rows on the same manifest"
            )
    # _per_seed_features sorts each seed's episodes by manifest index: rows line up episode by episode.
    return [np.concatenate([x, y], axis=1) for x, y in zip(_per_seed_features(a), _per_seed_features(b))]


def mcnemar_p(only_a: int, only_b: int) -> float:
    """McNemar's exact two-sided p for two agents scored on the same episodes: `only_a` episodes
    only the first solved, `only_b` only the second. Under the null each discordant episode is a
    fair coin, so p = 2 P(Binomial(n, 1/2) <= min), capped at 1; 1 with no discordant episode."""
    if only_a < 0 or only_b < 0:
        raise ValueError(f"counts must be >= 0, got {only_a} and {only_b}")
    n = only_a + only_b
    if n == 0:
        return 1.0
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2**n)


def paired_difference(a: TableRow, b: TableRow, resamples: int = 2000, seed: int = 0) -> dict[str, Stat]:
    """Column key -> Stat of b minus a (display units: SR in points), with a paired 95% interval.

    Both rows must hold the same seeds, each scored on the same manifest episodes (as a sweep's
    test evaluations are): every resample draws seeds, then episodes within them, and applies the
    same draws to both rows, so what the two agents share (an episode's difficulty) cancels and
    the interval is that of the difference, not of two overlapping intervals.
    """
    if resamples < 1:
        raise ValueError(f"paired_difference: resamples={resamples} must be >= 1")
    joint = _paired_features(a, b)
    f = len(_FEATURES)
    full = np.concatenate(joint).sum(axis=0)  # (2F,)
    boot = _bootstrap_totals(joint, resamples, np.random.default_rng(seed))  # (R, 2F)
    out = {}
    for col in COLUMNS:
        diff = _ratio(boot[:, f:], col) - _ratio(boot[:, :f], col)
        lo, hi = np.percentile(diff, [2.5, 97.5])
        out[col.key] = Stat(float(_ratio(full[f:], col) - _ratio(full[:f], col)), float(lo), float(hi))
    return out


# --- the table, computed once ------------------------------------------------------------------


def _fmt(x: float, decimals: int) -> str:
    s = f"{x:.{decimals}f}"
    return s[1:] if s.startswith("-") and float(s) == 0 else s  # no "-0.0" in a paper


def _cell(stat: Stat, col: Column, best: bool = False) -> Cell:
    """A statistic as the strings every format prints, at the column's decimals."""
    return Cell(
        stat, _fmt(stat.mean, col.decimals), _fmt(stat.lo, col.decimals), _fmt(stat.hi, col.decimals), best
    )


def format_lr(lr: float | None) -> str:
    """3e-4 style (mantissa without trailing zeros, exponent without padding); NO_LR if None."""
    if lr is None:
        return NO_LR
    mantissa, exponent = f"{lr:e}".split("e")
    mantissa = mantissa.rstrip("0").rstrip(".")
    return f"{mantissa}e{int(exponent)}"


def _best_flags(rows: Sequence[TableRow], means: list[dict[str, str]]) -> list[dict[str, bool]]:
    """Best per column within each benchmark (numbers across benchmarks are not comparable),
    on the rounded means a reader sees, so displayed ties are all bold. A benchmark with one
    row has nothing to be best against, so nothing in it is bold."""
    groups: dict[str, list[int]] = {}
    for i, row in enumerate(rows):
        groups.setdefault(row.benchmark, []).append(i)
    flags = [{c.key: False for c in COLUMNS} for _ in rows]
    for members in groups.values():
        if len(members) < 2:
            continue
        for col in COLUMNS:
            shown = {i: float(means[i][col.key]) for i in members}
            target = max(shown.values()) if col.higher_is_better else min(shown.values())
            for i, value in shown.items():
                flags[i][col.key] = value == target
    return flags


def build_table(rows: Sequence[TableRow], resamples: int = 2000, seed: int = 0) -> Table:
    """Summarise every row once; every format renders the resulting Table."""
    if not rows:
        raise ValueError("build_table: no rows to tabulate")
    stats = [summarize_row(row, resamples, seed) for row in rows]
    means = [{c.key: _fmt(s[c.key].mean, c.decimals) for c in COLUMNS} for s in stats]
    flags = _best_flags(rows, means)
    summaries = []
    for row, stat, best in zip(rows, stats, flags):
        cells = {c.key: _cell(stat[c.key], c, best[c.key]) for c in COLUMNS}
        summaries.append(
            RowSummary(
                benchmark=row.benchmark,
                finetuned=row.finetuned,
                agent=row.agent,
                lr=row.lr,
                lr_text=format_lr(row.lr),
                episodes=sum(len(v) for v in row.scores.values()),
                seeds=len(row.scores),
                cells=cells,
            )
        )
    return Table(
        columns=COLUMNS,
        rows=tuple(summaries),
        resamples=resamples,
        seed=seed,
        differences=_differences(rows, resamples, seed),
    )


BASELINE, CODEBOOK = paper_name("none"), paper_name("codebook")  # "EmbCLIP", "EmbCLIP-Codebook"


def _pairs(rows: Sequence[TableRow]) -> list[tuple[TableRow, TableRow]]:
    """(EmbCLIP row, EmbCLIP-Codebook row) of one benchmark and fine-tuned part, trained alike
    (one recipe, the model the only field that differs) and scored on the same seeds and episodes."""
    out = []
    for b in rows:
        if b.agent.model != CODEBOOK:
            continue
        twin = b.agent.twin(BASELINE)
        for a in rows:
            if (a.benchmark, a.finetuned, a.agent) == (b.benchmark, b.finetuned, twin) and _episode_ids(
                a
            ) == _episode_ids(b):
                out.append((a, b))
    return out


def _differences(rows: Sequence[TableRow], resamples: int, seed: int) -> tuple[Difference, ...]:
    out = []
    for a, b in _pairs(rows):
        d = paired_difference(a, b, resamples, seed)
        cells = {c.key: _cell(d[c.key], c) for c in COLUMNS}
        out.append(
            Difference(
                a.benchmark, a.finetuned, b.agent, a.agent, sum(len(v) for v in a.scores.values()), cells
            )
        )
    return tuple(out)


# --- formats: layout only, every number comes from the Table's strings -------------------------


@dataclass(frozen=True)
class Legend:
    """Short model cells for a printed table: each row's paper name, tagged by its recipe where the table holds several."""

    tags: dict[str, str]  # recipe -> "R1", "R2", ... (empty when every row shares one recipe)
    recipes: tuple[str, ...]  # the recipes in order of first appearance

    def cell(self, agent: AgentKey) -> str:
        return f"{agent.name} ({self.tags[agent.recipe]})" if self.tags else agent.name

    def pair(self, model: AgentKey, baseline: AgentKey) -> str:
        """A paired difference's cell: `EmbCLIP-Codebook − EmbCLIP`, the twins' shared recipe tagged once."""
        if model.recipe != baseline.recipe:
            return f"{self.cell(model)} − {self.cell(baseline)}"
        return f"{model.name} − {baseline.name}" + (f" ({self.tags[model.recipe]})" if self.tags else "")

    def lines(self) -> list[str]:
        """What the table's footnote says: the one recipe every row shares, or each tag's."""
        named = [r for r in self.recipes if r]
        if not named:
            return []
        if not self.tags:
            return [f"Recipe of every row: {named[0]}"]
        return [f"{self.tags[r]}: {r or 'the paper’s recipe'}" for r in self.recipes]


def legend(agents: Sequence[AgentKey]) -> Legend:
    """The recipes of `agents` in order of first appearance, tagged R1, R2, ... only if there are several."""
    recipes = tuple(dict.fromkeys(agent.recipe for agent in agents))
    return Legend({r: f"R{i}" for i, r in enumerate(recipes, 1)} if len(recipes) > 1 else {}, recipes)


def _md_escape(text: str) -> str:
    return text.replace("\\", "\\\\").replace("|", "\\|")  # a bare | would split the cell


def to_markdown(t: Table) -> str:
    """GitHub markdown: `mean [lo, hi]` per cell, the best mean in **bold**; model cells are the paper's
    names, and the recipe behind them is stated once below the table (full labels: CSV and JSON)."""
    key = legend([r.agent for r in t.rows] + [d.baseline_key for d in t.differences])
    head = [*LABELS, *(c.header for c in t.columns), "n", "seeds"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * 4 + "---:|" * (len(t.columns) + 2)]
    for r in t.rows:
        cells = [_md_escape(x) for x in (r.benchmark, r.finetuned, key.cell(r.agent), r.lr_text)]
        for c in t.columns:
            cell = r.cells[c.key]
            mean = f"**{cell.mean}**" if cell.best else cell.mean
            cells.append(f"{mean} [{cell.lo}, {cell.hi}]")
        cells += [str(r.episodes), str(r.seeds)]
        lines.append("| " + " | ".join(cells) + " |")
    if t.differences:
        lines += [
            "",
            "Paired difference, each codebook agent minus its EmbCLIP twin (same seeds and episodes), 95% interval:",
            "",
        ]
        lines += [
            "| Benchmark | Fine-tuned | Model | " + " | ".join(c.header for c in t.columns) + " | pairs |",
            "|" + "---|" * 3 + "---:|" * (len(t.columns) + 1),
        ]
        for d in t.differences:
            cells = [_md_escape(x) for x in (d.benchmark, d.finetuned, key.pair(d.model_key, d.baseline_key))]
            cells += [f"{d.cells[c.key].mean} [{d.cells[c.key].lo}, {d.cells[c.key].hi}]" for c in t.columns]
            lines.append("| " + " | ".join([*cells, str(d.episodes)]) + " |")
    if key.lines():
        lines += ["", *(f"{_md_escape(line)}  " for line in key.lines())]
    return "\n".join(lines) + "\n"


def to_csv(t: Table) -> str:
    """One column per number (SR, SR_lo, SR_hi, ...), no bold; LR empty when there is none. The
    main table only: the paired differences are in the markdown, LaTeX and JSON."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    stat_heads = [f"{c.header}{suffix}" for c in t.columns for suffix in ("", "_lo", "_hi")]
    writer.writerow([*LABELS, *stat_heads, "n", "seeds"])
    for r in t.rows:
        stats = [x for c in t.columns for x in (r.cells[c.key].mean, r.cells[c.key].lo, r.cells[c.key].hi)]
        lr = "" if r.lr is None else r.lr_text
        writer.writerow([r.benchmark, r.finetuned, r.model, lr, *stats, r.episodes, r.seeds])
    return buf.getvalue()


_TEX = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    NO_LR: "---",
}


def latex_escape(text: str) -> str:
    """Plain text -> LaTeX source: the characters LaTeX treats specially, one by one."""
    return "".join(_TEX.get(ch, ch) for ch in text)


def to_latex(t: Table) -> str:
    """A booktabs tabular (wrap it in your own table float): the benchmark is named on its
    first row, a \\midrule separates benchmarks, the best mean is \\textbf."""
    key = legend([r.agent for r in t.rows] + [d.baseline_key for d in t.differences])
    head = [*LABELS, *(c.latex for c in t.columns), "$n$", "Seeds"]
    out = [
        rf"\begin{{tabular}}{{llll{'r' * (len(t.columns) + 2)}}}",
        r"\toprule",
        " & ".join(head) + r" \\",
        r"\midrule",
    ]
    previous: str | None = None
    for r in t.rows:
        if previous is not None and r.benchmark != previous:
            out.append(r"\midrule")
        cells = [latex_escape(r.benchmark) if r.benchmark != previous else ""]
        cells += [latex_escape(x) for x in (r.finetuned, key.cell(r.agent), r.lr_text)]
        for c in t.columns:
            cell = r.cells[c.key]
            mean = rf"\textbf{{{cell.mean}}}" if cell.best else cell.mean
            cells.append(rf"{mean} {{\scriptsize [{cell.lo}, {cell.hi}]}}")
        cells += [str(r.episodes), str(r.seeds)]
        out.append(" & ".join(cells) + r" \\")
        previous = r.benchmark
    out += [r"\bottomrule", r"\end{tabular}"]
    if t.differences:
        # A second tabular: the paired differences (codebook minus its EmbCLIP twin).
        out += ["", rf"\begin{{tabular}}{{lll{'r' * (len(t.columns) + 1)}}}", r"\toprule"]
        out.append(
            " & ".join(
                ["Benchmark", "Fine-tuned", r"Model $-$ baseline", *(c.latex for c in t.columns), "Pairs"]
            )
            + r" \\"
        )
        out.append(r"\midrule")
        for d in t.differences:
            cells = [
                latex_escape(d.benchmark),
                latex_escape(d.finetuned),
                latex_escape(key.pair(d.model_key, d.baseline_key)).replace("−", "$-$"),
            ]
            cells += [
                rf"{d.cells[c.key].mean} {{\scriptsize [{d.cells[c.key].lo}, {d.cells[c.key].hi}]}}"
                for c in t.columns
            ]
            out.append(" & ".join([*cells, str(d.episodes)]) + r" \\")
        out += [r"\bottomrule", r"\end{tabular}"]
    if key.lines():
        out += [
            "",
            *(f"% {line}" for line in key.lines()),
            r"\par\footnotesize " + r" \\ ".join(latex_escape(line) for line in key.lines()),
        ]
    return "\n".join(out) + "\n"


def to_json(t: Table) -> str:
    """The same rounded numbers as JSON numbers (float of the printed string), a `best` flag
    per cell, and how the intervals were made."""
    doc = {
        "interval": "95% percentile, hierarchical bootstrap (seeds, then episodes within seeds)",
        "resamples": t.resamples,
        "seed": t.seed,
        "columns": [
            {
                "key": c.key,
                "header": c.header,
                "higher_is_better": c.higher_is_better,
                "scale": c.scale,
                "decimals": c.decimals,
            }
            for c in t.columns
        ],
        "rows": [
            {
                "benchmark": r.benchmark,
                "finetuned": r.finetuned,
                "model": r.model,
                "lr": r.lr,
                "n": r.episodes,
                "seeds": r.seeds,
                "cells": {
                    c.key: {
                        "mean": float(r.cells[c.key].mean),
                        "lo": float(r.cells[c.key].lo),
                        "hi": float(r.cells[c.key].hi),
                        "best": r.cells[c.key].best,
                    }
                    for c in t.columns
                },
            }
            for r in t.rows
        ],
        "differences": [
            {
                "benchmark": d.benchmark,
                "finetuned": d.finetuned,
                "model": d.model,
                "baseline": d.baseline,
                "pairs": d.episodes,
                "cells": {
                    c.key: {
                        "mean": float(d.cells[c.key].mean),
                        "lo": float(d.cells[c.key].lo),
                        "hi": float(d.cells[c.key].hi),
                    }
                    for c in t.columns
                },
            }
            for d in t.differences
        ],
        "difference": "model minus baseline, paired over seeds and manifest episodes (the same bootstrap draws for both rows)",
    }
    return json.dumps(doc, indent=2, ensure_ascii=False) + "\n"


def to_html(t: Table) -> str:
    """The markdown's table as HTML (`transfer report`): the best mean in <b>, each number cell
    carrying its key and mean as data attributes (what a reader of the page checks against JSON)."""
    key = legend([r.agent for r in t.rows] + [d.baseline_key for d in t.differences])

    def cell(k: str, c: Cell, bold: bool) -> str:
        mean = f"<b>{c.mean}</b>" if bold else c.mean
        return (
            f'<td class="num" data-key="{k}" data-mean="{c.mean}">{mean} <small>[{c.lo}, {c.hi}]</small></td>'
        )

    head = "".join(
        f"<th>{html.escape(h)}</th>" for h in (*LABELS, *(c.header for c in t.columns), "n", "seeds")
    )
    out = ['<table class="results"><thead><tr>' + head + "</tr></thead><tbody>"]
    for r in t.rows:
        labels = "".join(
            f"<td>{html.escape(x)}</td>" for x in (r.benchmark, r.finetuned, key.cell(r.agent), r.lr_text)
        )
        nums = "".join(cell(c.key, r.cells[c.key], r.cells[c.key].best) for c in t.columns)
        out.append(f'<tr class="row">{labels}{nums}<td>{r.episodes}</td><td>{r.seeds}</td></tr>')
    out.append("</tbody></table>")
    if t.differences:
        out.append(
            "<p>Paired difference, each codebook agent minus its EmbCLIP twin (same seeds and episodes), 95% interval:</p>"
        )
        head = "".join(
            f"<th>{h}</th>"
            for h in ("Benchmark", "Fine-tuned", "Model", *(c.header for c in t.columns), "pairs")
        )
        out.append('<table class="differences"><thead><tr>' + head + "</tr></thead><tbody>")
        for d in t.differences:
            labels = "".join(
                f"<td>{html.escape(x)}</td>"
                for x in (d.benchmark, d.finetuned, key.pair(d.model_key, d.baseline_key))
            )
            nums = "".join(cell(c.key, d.cells[c.key], False) for c in t.columns)
            out.append(f'<tr class="difference">{labels}{nums}<td>{d.episodes}</td></tr>')
        out.append("</tbody></table>")
    out += [f'<p class="recipe">{html.escape(line)}</p>' for line in key.lines()]
    return "\n".join(out) + "\n"


FORMATS: dict[str, Callable[[Table], str]] = {
    "md": to_markdown,
    "csv": to_csv,
    "latex": to_latex,
    "json": to_json,
}


# --- from the evaluator's records --------------------------------------------------------------


def score_from_record(episode: int, record: EpisodeRecord) -> EpisodeScore:
    """An EpisodeScore from a domains.metrics.EpisodeRecord, by domains.metrics' own formulas.

    SPL and SEL are one-episode calls of metrics.spl / metrics.sel: each per-episode term is
    then exactly S_i b_i / max(b_i, g_i) with the same zero-denominator rule, so the mean over a
    row's scores equals metrics.spl over the same records.
    """
    s = [record.success]
    return EpisodeScore(
        episode=episode,
        success=bool(record.success),
        length=record.length,
        spl=metrics.spl(s, [record.shortest_path], [record.path_length]),
        sel=metrics.sel(s, [record.shortest_length], [record.length]),
        invalid=record.invalid,
        curvature=metrics.trajectory_curvature(np.asarray(record.positions, dtype=float)),
    )
