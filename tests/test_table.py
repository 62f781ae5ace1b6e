"""The paper table (transfer.report.table): hand-computed statistics, the hierarchical
bootstrap's behaviour, bold, escaping, and four formats that print the same numbers."""

from __future__ import annotations

import csv
import io
import json
import math
import re

import numpy as np
import pytest

from domains import metrics
from domains.metrics import EpisodeRecord
from transfer.report.table import (
    COLUMNS,
    FORMATS,
    AgentKey,
    EpisodeScore,
    TableRow,
    build_table,
    format_lr,
    mcnemar_p,
    paired_difference,
    score_from_record,
    split_by_goal,
    summarize_row,
    to_csv,
    to_json,
    to_latex,
    to_markdown,
)

KEYS = [c.key for c in COLUMNS]


def ep(
    i: int,
    success: bool = True,
    length: int = 10,
    spl: float | None = None,
    sel: float | None = None,
    invalid: int = 0,
    curvature: float = 0.1,
) -> EpisodeScore:
    """An episode score; spl/sel default to 0.5 on success, 0 on failure."""
    default = 0.5 if success else 0.0
    return EpisodeScore(
        i,
        success,
        length,
        default if spl is None else spl,
        default if sel is None else sel,
        invalid,
        curvature,
    )


def row(
    scores: dict[int, list[EpisodeScore]],
    model: str = "EmbCLIP",
    benchmark: str = "sapien-scenes",
    finetuned: str = "Adaptation Module",
    lr: float | None = 3e-4,
) -> TableRow:
    return TableRow(benchmark, finetuned, AgentKey.parse(model), lr, scores)


def random_row(
    rng: np.random.Generator, n: int, p: float, seeds: int = 1, model: str = "EmbCLIP"
) -> TableRow:
    """Seeds of n episodes each, success with probability p, the rest drawn plausibly."""
    scores = {}
    for s in range(seeds):
        eps = []
        for i in range(n):
            ok = bool(rng.random() < p)
            length = int(rng.integers(5, 100))
            eff = float(rng.uniform(0.2, 1.0)) if ok else 0.0
            eps.append(
                EpisodeScore(
                    i, ok, length, eff, eff * 0.9, int(rng.integers(0, length + 1)), float(rng.uniform(0, 1))
                )
            )
        scores[s] = eps
    return row(scores, model=model)


# --- columns and hand-computed statistics ------------------------------------------------------


def test_columns_directions_scales_and_decimals() -> None:
    assert KEYS == ["sr", "el", "spl", "sel", "invalid_pct", "curvature"]
    by_key = {c.key: c for c in COLUMNS}
    assert {k for k, c in by_key.items() if c.higher_is_better} == {"sr", "spl", "sel"}
    assert [by_key[k].scale for k in KEYS] == [100.0, 1.0, 100.0, 100.0, 100.0, 1.0]
    assert [by_key[k].decimals for k in KEYS] == [1, 1, 1, 1, 1, 3]
    assert set(FORMATS) == {"md", "csv", "latex", "json"}


def test_summarize_row_hand_values() -> None:
    r = row(
        {
            0: [ep(0, True, 10, 0.5, 0.4, 1, 0.2), ep(1, False, 30, 0.0, 0.0, 9, 0.4)],
            1: [ep(0, True, 20, 1.0, 0.8, 0, 0.1)],
        }
    )
    s = summarize_row(r, resamples=200)
    assert s["sr"].mean == pytest.approx(100 * 2 / 3)
    assert s["el"].mean == pytest.approx(20.0)
    assert s["spl"].mean == pytest.approx(100 * 1.5 / 3)
    assert s["sel"].mean == pytest.approx(100 * 1.2 / 3)
    assert s["invalid_pct"].mean == pytest.approx(100 * 10 / 60)
    assert s["curvature"].mean == pytest.approx(0.7 / 3)


def test_invalid_pct_is_pooled_not_mean_of_episode_percentages() -> None:
    # 1/2 invalid in a short episode, 0/98 in a long one: mean of rates 25 %, pooled 1 %.
    r = row({0: [ep(0, length=2, invalid=1), ep(1, length=98, invalid=0)]})
    s = summarize_row(r, resamples=200)
    assert s["invalid_pct"].mean == pytest.approx(1.0)
    assert s["invalid_pct"].mean != pytest.approx(np.mean([50.0, 0.0]))
    assert s["invalid_pct"].mean == pytest.approx(metrics.invalid_action_pct([1, 0], [2, 98]))


def test_no_actions_gives_zero_invalid_pct() -> None:
    s = summarize_row(row({0: [ep(0, length=0), ep(1, length=0)]}), resamples=50)
    assert (s["invalid_pct"].mean, s["invalid_pct"].lo, s["invalid_pct"].hi) == (0.0, 0.0, 0.0)


def test_two_seeds_with_equal_values_give_a_degenerate_interval() -> None:
    same = [ep(i, True, 12, 0.75, 0.5, 3, 0.25) for i in range(5)]
    t = build_table([row({0: same, 1: same})], resamples=300)
    cells = t.rows[0].cells
    expected = {
        "sr": "100.0",
        "el": "12.0",
        "spl": "75.0",
        "sel": "50.0",
        "invalid_pct": "25.0",
        "curvature": "0.250",
    }
    for key, text in expected.items():
        assert (cells[key].mean, cells[key].lo, cells[key].hi) == (text, text, text), key
        assert cells[key].stat.hi - cells[key].stat.lo == pytest.approx(0.0, abs=1e-9)
    assert (t.rows[0].episodes, t.rows[0].seeds) == (10, 2)


# --- the bootstrap -----------------------------------------------------------------------------


def test_same_seed_same_table_and_input_order_does_not_matter() -> None:
    rng = np.random.default_rng(1)
    r = random_row(rng, 40, 0.6, seeds=3)
    shuffled = row({s: list(reversed(r.scores[s])) for s in reversed(sorted(r.scores))})
    a, b = build_table([r], seed=7), build_table([shuffled], seed=7)
    assert to_json(a) == to_json(b)
    other = summarize_row(r, seed=8)
    assert any(other[k] != a.rows[0].cells[k].stat for k in KEYS)


def test_a_rows_interval_does_not_depend_on_the_other_rows() -> None:
    rng = np.random.default_rng(2)
    r1, r2 = random_row(rng, 30, 0.5), random_row(rng, 30, 0.7, model="EmbCLIP-Codebook")
    alone = build_table([r2]).rows[0].cells
    together = build_table([r1, r2]).rows[1].cells
    assert all(alone[k].stat == together[k].stat for k in KEYS)


def test_intervals_contain_the_mean() -> None:
    rng = np.random.default_rng(3)
    for seeds in (1, 3):
        for p in (0.2, 0.5, 0.9):
            stats = summarize_row(random_row(rng, 60, p, seeds=seeds))
            for key in KEYS:
                assert stats[key].lo <= stats[key].mean <= stats[key].hi, (seeds, p, key)
                assert stats[key].lo < stats[key].hi, (seeds, p, key)


def test_more_episodes_from_the_same_distribution_narrow_the_interval() -> None:
    pattern = [ep(0, True, 10), ep(1, False, 40, invalid=5), ep(2, True, 20, invalid=1), ep(3, True, 15)]

    def repeated(times: int) -> TableRow:
        eps = [
            ep(4 * k + i, e.success, e.length, e.spl, e.sel, e.invalid, e.curvature)
            for k in range(times)
            for i, e in enumerate(pattern)
        ]
        return row({0: eps})

    small, large = summarize_row(repeated(10)), summarize_row(repeated(100))
    for key in ("sr", "el", "spl", "invalid_pct"):
        assert large[key].mean == pytest.approx(small[key].mean)
        assert large[key].hi - large[key].lo < 0.5 * (small[key].hi - small[key].lo), key


def test_seed_to_seed_spread_widens_the_interval() -> None:
    # Seeds at 20 % and 80 %: hierarchical resampling sees the training noise that pooling
    # both seeds into one would hide.
    low = [ep(i, i % 5 == 0) for i in range(50)]
    high = [ep(i, i % 5 != 0) for i in range(50)]
    two_seeds = summarize_row(row({0: low, 1: high}))["sr"]
    pooled = summarize_row(row({0: low + [ep(50 + e.episode, e.success) for e in high]}))["sr"]
    assert two_seeds.mean == pytest.approx(pooled.mean) == pytest.approx(50.0)
    assert two_seeds.hi - two_seeds.lo > 1.5 * (pooled.hi - pooled.lo)


def test_one_seed_is_an_episode_bootstrap() -> None:
    # Reference: a plain episode bootstrap of SR with its own generator; the intervals agree
    # to Monte-Carlo error.
    rng = np.random.default_rng(4)
    r = random_row(rng, 200, 0.4)
    got = summarize_row(r, resamples=4000)["sr"]
    s = np.array([e.success for e in r.scores[0]], dtype=float)
    ref = rng.choice(s, size=(4000, len(s))).mean(axis=1) * 100
    lo, hi = np.percentile(ref, [2.5, 97.5])
    assert got.lo == pytest.approx(lo, abs=1.5) and got.hi == pytest.approx(hi, abs=1.5)


# --- bold --------------------------------------------------------------------------------------


def test_bold_lands_on_max_sr_and_min_el_and_curvature() -> None:
    a = row({0: [ep(0, True, 30, curvature=0.3), ep(1, True, 30, curvature=0.3)]}, model="A")
    b = row({0: [ep(0, True, 10, curvature=0.5), ep(1, False, 10, curvature=0.5)]}, model="B")
    c = row({0: [ep(0, False, 20, curvature=0.1), ep(1, False, 20, curvature=0.1)]}, model="C")
    t = build_table([a, b, c], resamples=100)
    best = {k: [r.model for r in t.rows if r.cells[k].best] for k in KEYS}
    assert best["sr"] == ["A"] and best["spl"] == ["A"]
    assert best["el"] == ["B"]
    assert best["curvature"] == ["C"]
    assert best["invalid_pct"] == ["A", "B", "C"]  # all 0.0: a tie, all bold
    md = to_markdown(t)
    assert "**100.0** [100.0, 100.0]" in md and "**10.0**" in md and "**0.100**" in md


def test_best_is_decided_on_the_rounded_means() -> None:
    # EL 20.04 and 20.00 both print as 20.0: a reader sees a tie, so both are bold.
    a = row({0: [ep(i, length=20) for i in range(24)] + [ep(24, length=21)]}, model="A")
    b = row({0: [ep(i, length=20) for i in range(25)]}, model="B")
    t = build_table([a, b], resamples=100)
    assert t.rows[0].cells["el"].stat.mean > t.rows[1].cells["el"].stat.mean
    assert [r.cells["el"].mean for r in t.rows] == ["20.0", "20.0"]
    assert all(r.cells["el"].best for r in t.rows)


def test_best_is_per_benchmark_and_a_lone_row_is_not_bold() -> None:
    a = row({0: [ep(0, True), ep(1, True)]}, model="A", benchmark="sapien-scenes")
    b = row({0: [ep(0, False), ep(1, True)]}, model="B", benchmark="sapien-scenes")
    c = row({0: [ep(0, False), ep(1, False)]}, model="A", benchmark="pybullet-houses")
    t = build_table([a, b, c], resamples=100)
    assert [r.cells["sr"].best for r in t.rows] == [True, False, False]


# --- formats -----------------------------------------------------------------------------------

MEAN_CI = re.compile(r"^(?:\*\*)?([\d.]+)(?:\*\*)? \[([\d.]+), ([\d.]+)\]$")
TEX_CI = re.compile(r"^(?:\\textbf\{)?([\d.]+)\}? \{\\scriptsize \[([\d.]+), ([\d.]+)\]\}$")


def parse_markdown(text: str) -> list[dict]:
    lines = text.strip().splitlines()
    assert re.fullmatch(r"\|(---\|){4}(---:\|){8}", lines[1])
    out = []
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip("|").split(" | ")]
        stats = [MEAN_CI.match(c) for c in cells[4:-2]]
        out.append(
            {
                "lr": cells[3],
                "n": int(cells[-2]),
                "seeds": int(cells[-1]),
                "stats": [m.groups() for m in stats],
                "best": [c.startswith("**") for c in cells[4:-2]],
            }
        )
    return out


def parse_latex(text: str) -> list[dict]:
    body = text.split("\\midrule\n", 1)[1].split("\\bottomrule")[0]
    out = []
    for line in body.splitlines():
        if line == r"\midrule":
            continue
        cells = line.removesuffix(r" \\").split(" & ")
        stats = [TEX_CI.match(c) for c in cells[4:-2]]
        out.append(
            {
                "lr": cells[3],
                "n": int(cells[-2]),
                "seeds": int(cells[-1]),
                "stats": [m.groups() for m in stats],
                "best": [c.startswith(r"\textbf") for c in cells[4:-2]],
            }
        )
    return out


def parse_csv(text: str) -> list[dict]:
    rows = list(csv.DictReader(io.StringIO(text)))
    return [
        {
            "lr": r["LR"],
            "n": int(r["n"]),
            "seeds": int(r["seeds"]),
            "stats": [(r[c.header], r[f"{c.header}_lo"], r[f"{c.header}_hi"]) for c in COLUMNS],
        }
        for r in rows
    ]


def test_all_formats_print_the_same_numbers() -> None:
    rng = np.random.default_rng(6)
    rows = [
        random_row(rng, 30, 0.4, seeds=2),
        random_row(rng, 25, 0.7, seeds=3, model="EmbCLIP-Codebook"),
        row({0: [ep(0), ep(1, False)]}, finetuned="Zero-shot", lr=None),
    ]
    t = build_table(rows, resamples=300)
    md, tex, table_csv = parse_markdown(to_markdown(t)), parse_latex(to_latex(t)), parse_csv(to_csv(t))
    js = json.loads(to_json(t))["rows"]
    assert len(md) == len(tex) == len(table_csv) == len(js) == 3
    for i, summary in enumerate(t.rows):
        expected = [(summary.cells[k].mean, summary.cells[k].lo, summary.cells[k].hi) for k in KEYS]
        assert md[i]["stats"] == tex[i]["stats"] == table_csv[i]["stats"] == expected
        assert [tuple(js[i]["cells"][k][f] for f in ("mean", "lo", "hi")) for k in KEYS] == [
            tuple(float(x) for x in triple) for triple in expected
        ]
        flags = [summary.cells[k].best for k in KEYS]
        assert md[i]["best"] == tex[i]["best"] == [js[i]["cells"][k]["best"] for k in KEYS] == flags
        assert md[i]["n"] == tex[i]["n"] == table_csv[i]["n"] == js[i]["n"] == summary.episodes
        assert md[i]["seeds"] == tex[i]["seeds"] == table_csv[i]["seeds"] == js[i]["seeds"] == summary.seeds
    assert [m["lr"] for m in md] == ["3e-4", "3e-4", "—"]
    assert [x["lr"] for x in tex] == ["3e-4", "3e-4", "---"]
    assert [x["lr"] for x in table_csv] == ["3e-4", "3e-4", ""]
    assert [x["lr"] for x in js] == [3e-4, 3e-4, None]
    assert "**" not in to_csv(t) and "**" not in to_json(t)
    assert all(isinstance(f(t), str) and f(t).endswith("\n") for f in FORMATS.values())


def test_csv_headers() -> None:
    t = build_table([row({0: [ep(0)]})], resamples=10)
    header = to_csv(t).splitlines()[0].split(",")
    assert header[:7] == ["Benchmark", "Fine-tuned", "Model", "LR", "SR", "SR_lo", "SR_hi"]
    assert header[-2:] == ["n", "seeds"] and "Invalid %_hi" in header


def test_latex_is_booktabs_and_escapes_special_characters() -> None:
    odd = row({0: [ep(0)]}, benchmark="sapien_scenes", model="50% Codebook & #1 {x}", finetuned="a_b")
    other = row({0: [ep(0, False)]}, benchmark="sapien_scenes", model="EmbCLIP")
    tex = to_latex(build_table([odd, other], resamples=10))
    lines = tex.splitlines()
    assert lines[0].startswith(r"\begin{tabular}{llll") and lines[-1] == r"\end{tabular}"
    assert lines[1] == r"\toprule" and lines[3] == r"\midrule" and lines[-2] == r"\bottomrule"
    assert r"sapien\_scenes & a\_b & 50\% Codebook \& \#1 \{x\} & 3e-4 & \textbf{100.0}" in tex
    assert r"Invalid \% $\downarrow$" in lines[2] and r"\scriptsize [" in tex
    assert not re.search(r"(?<!\\)[%&_#]", tex.replace(" & ", " "))
    assert lines[5].startswith(" & Adaptation Module & EmbCLIP")  # benchmark named once per group


def test_latex_separates_benchmarks_with_a_midrule() -> None:
    rows = [row({0: [ep(0)]}, benchmark="b1"), row({0: [ep(0)]}, benchmark="b2")]
    body = to_latex(build_table(rows, resamples=10)).splitlines()
    assert body[4].startswith("b1 & ") and body[5] == r"\midrule" and body[6].startswith("b2 & ")


def test_markdown_escapes_pipes() -> None:
    md = to_markdown(build_table([row({0: [ep(0)]}, model="a|b")], resamples=10))
    assert r"a\|b" in md


def test_format_lr() -> None:
    assert [format_lr(x) for x in (3e-4, 1e-3, 2.5e-4, 1.0, None)] == ["3e-4", "1e-3", "2.5e-4", "1e0", "—"]


def test_the_bootstrap_seed_fixes_the_intervals_and_another_seed_moves_them() -> None:
    rows = [row({0: [ep(i, i % 3 == 0) for i in range(30)], 1: [ep(i, i % 2 == 0) for i in range(30)]})]
    a, b, c = (to_json(build_table(rows, resamples=200, seed=s)) for s in (3, 3, 4))
    assert a == b and a != c
    sr = build_table(rows, resamples=200, seed=3).rows[0].cells["sr"]
    assert sr.stat.lo < sr.stat.mean < sr.stat.hi  # a real interval around the mean


# --- bad input ---------------------------------------------------------------------------------


def test_empty_rows_and_empty_scores_are_one_line_errors() -> None:
    with pytest.raises(ValueError, match="no rows"):
        build_table([])
    with pytest.raises(ValueError, match=r"sapien-scenes / Adaptation Module / Broken: no scores") as err:
        build_table([row({0: [ep(0)]}), row({}, model="Broken")])
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match=r"Broken: seed 2 has no episodes"):
        summarize_row(row({1: [ep(0)], 2: []}, model="Broken"))
    with pytest.raises(ValueError, match=r"seed 1 lists episode 4 more than once"):
        summarize_row(row({1: [ep(4), ep(4)]}))
    with pytest.raises(ValueError, match="resamples"):
        summarize_row(row({0: [ep(0)]}), resamples=0)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"length": 3, "invalid": 4}, "invalid=4"),
        ({"spl": 1.2}, "spl=1.2"),
        ({"success": False, "sel": 0.3}, "failed episode"),
        ({"curvature": float("nan")}, "curvature"),
    ],
)
def test_episode_score_rejects_impossible_values(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ep(0, **kwargs)


# --- from domains.metrics records --------------------------------------------------------------


def make_record(
    success: bool,
    moves: list[tuple[float, float]],
    shortest_path: float,
    shortest_length: int,
    invalid: int = 0,
) -> EpisodeRecord:
    positions = tuple(moves)
    length = len(positions) - 1
    path = float(sum(np.hypot(*np.subtract(b, a)) for a, b in zip(positions, positions[1:])))
    return EpisodeRecord(
        success=success,
        length=length,
        path_length=path,
        shortest_path=shortest_path,
        shortest_length=shortest_length,
        positions=positions,
        invalid=invalid,
        actions=tuple([0] * length),
    )


def test_score_from_record_matches_domains_metrics() -> None:
    records = [
        make_record(True, [(0, 0), (1, 0), (1, 1), (2, 1), (2, 2)], 2.9, 3, invalid=1),
        make_record(False, [(0, 0), (0, 0), (1, 0)], 1.0, 2, invalid=1),
        make_record(True, [(0, 0)], 0.0, 0),  # already at the goal: the zero-denominator rule
        make_record(True, [(0, 0), (0.5, 0.2), (1.0, 0.1), (1.5, 0.6)], 2.0, 6),
    ]
    scores = [score_from_record(i, r) for i, r in enumerate(records)]
    assert scores[2].spl == 1.0 and scores[2].sel == 1.0 and scores[1].spl == 0.0
    summary = metrics.summarize(records, ["a"])
    assert np.mean([s.spl for s in scores]) == pytest.approx(summary["spl"])
    assert np.mean([s.sel for s in scores]) == pytest.approx(summary["sel"])
    stats = summarize_row(row({0: scores}), resamples=50)
    assert stats["sr"].mean == pytest.approx(100 * summary["success_rate"])
    assert stats["el"].mean == pytest.approx(summary["episode_length"])
    assert stats["spl"].mean == pytest.approx(100 * summary["spl"])
    assert stats["sel"].mean == pytest.approx(100 * summary["sel"])
    assert stats["invalid_pct"].mean == pytest.approx(summary["invalid_action_pct"])
    assert stats["curvature"].mean == pytest.approx(summary["curvature"])


def test_agents_pretrained_another_way_get_their_own_label() -> None:
    from transfer.config import load_config
    from transfer.report.collect import agent_label

    def label(*overrides: str) -> str:
        return agent_label(load_config("smoke", overrides=list(overrides)).model_dump(mode="json"))

    assert label() == "EmbCLIP-Codebook" and label("model.bottleneck=none") == "EmbCLIP"
    assert label("model.backbone=seg_cnn") == "EmbCLIP-Codebook [seg_cnn]"
    assert label("ppo.imitation_steps=100", "model.bottleneck=none") == "EmbCLIP + DAgger"
    # never one row
    assert len({label(), label("model.backbone=seg_cnn"), label("ppo.imitation_steps=100")}) == 3
    assert label("model.backbone=semantic_oracle") == "EmbCLIP-Codebook [semantic_oracle, privileged]"
    # Lever switches that are not the paper's are named; coverage's cell and decay only when the bonus is on.
    assert label("domain.reward.shaping=delta") == "EmbCLIP-Codebook {shaping=delta}"
    assert (
        label("domain.failed_done_ends=false", "domain.reward.failed_stop=-0.05")
        == "EmbCLIP-Codebook {failed_stop=-0.05, failed_done_ends=False}"
    )
    assert label("domain.reward.coverage_cell=1.0") == "EmbCLIP-Codebook"
    assert label("domain.reward.coverage=0.25") == "EmbCLIP-Codebook {coverage=0.25}"
    assert (
        label("ppo.minibatches=4", "ppo.stop_aux_coef=1.0")
        == "EmbCLIP-Codebook {minibatches=4, stop_aux=1.0}"
    )
    assert label("ppo.goal_aux_coef=0.5") == "EmbCLIP-Codebook {goal_aux=0.5}"
    assert label("ppo.lr=1e-3", "ppo.goal_aux_coef=1.0") == "EmbCLIP-Codebook {lr=0.001, goal_aux=1.0}"
    # The exploring teacher is named only where there is an imitation warm-up for it to teach.
    assert (
        label("ppo.imitation_steps=100", "ppo.teacher=explorer")
        == "EmbCLIP-Codebook + DAgger {teacher=explorer}"
    )
    assert label("ppo.teacher=explorer") == "EmbCLIP-Codebook"
    # PPO's own lr after the warm-up, likewise only with a warm-up.
    assert label("ppo.imitation_steps=100", "ppo.rl_lr=2e-4") == "EmbCLIP-Codebook + DAgger {rl_lr=0.0002}"
    assert label("ppo.rl_lr=2e-4") == "EmbCLIP-Codebook"
    assert label("ppo.lr_schedule=[[1000000,1e-4]]") == "EmbCLIP-Codebook {lr_schedule=1000000:0.0001}"
    assert (
        label("ppo.imitation_steps=100", "ppo.kickstart_coef=0.5")
        == "EmbCLIP-Codebook + DAgger {kickstart=0.5}"
    )
    # Kickstarting acts without a warm-up too, and names its teacher then.
    assert (
        label("ppo.kickstart_coef=0.5", "ppo.teacher=explorer")
        == "EmbCLIP-Codebook {kickstart=0.5, teacher=explorer}"
    )


def test_an_adapted_rows_name_carries_the_adaptations_own_switches() -> None:
    from transfer.config import load_config
    from transfer.report.collect import adapted_label

    def label(trainable: list[str], *overrides: str) -> str:
        # at the paper's adaptation schedule unless an override names another
        paper = ["ppo.rollout_stages=[[128, 0]]", "ppo.minibatches=1"]
        return adapted_label(
            {
                **load_config("smoke", overrides=[*paper, *overrides]).model_dump(mode="json"),
                "adapt": {"trainable": trainable},
            }
        )

    assert label(["adaptation"]) == "Adaptation Module"  # the paper's: RL alone
    assert (
        label(["adaptation"], "ppo.kickstart_coef=1.0", "ppo.teacher=explorer")
        == "Adaptation Module {kickstart=1, teacher=explorer}"
    )
    assert (
        label(["adaptation", "codebook", "policy"], "ppo.kickstart_coef=1.0")
        == "Entire Model {kickstart=1, teacher=expert}"
    )
    assert (
        label(["adaptation"], "ppo.imitation_steps=500")
        == "Adaptation Module {imitation_steps=500, teacher=expert}"
    )
    # an unread teacher; lr is its own column
    assert label(["adaptation"], "ppo.teacher=explorer", "ppo.lr=1e-3") == "Adaptation Module"
    # a PPO schedule other than the paper's adaptation schedule (rollouts of 128, one minibatch) is named
    assert label(["adaptation"], "ppo.rollout_stages=[[16, 0]]") == "Adaptation Module {rollout=16}"
    assert (
        label(
            ["adaptation"], "ppo.rollout_stages=[[32, 100000], [64, 100000], [128, 0]]", "ppo.minibatches=4"
        )
        == "Adaptation Module {rollout=32:100000,64:100000,128, minibatches=4}"
    )


# --- the paired difference (codebook minus baseline) --------------------------------------------


def test_paired_difference_on_hand_built_episodes() -> None:
    """b succeeds where a does on episodes 0 and 3, and also on 1: the per-episode differences are
    0, 1, 0, 0, so the paired SR difference is +25 points with an interval of a Binomial(4, 1/4)
    times 25: P(0 of 4) = 0.316 > 2.5% puts the low end at 0; P(<= 2) = 0.949 < 97.5% <= P(<= 3)
    puts the high end at 75."""
    a = row({0: [ep(0, True), ep(1, False), ep(2, False), ep(3, True)]})
    b = row({0: [ep(0, True), ep(1, True), ep(2, False), ep(3, True)]}, model="EmbCLIP-Codebook")
    d = paired_difference(a, b, resamples=20000, seed=0)
    assert (
        d["sr"].mean == pytest.approx(25.0)
        and d["sr"].lo == pytest.approx(0.0)
        and d["sr"].hi == pytest.approx(75.0)
    )
    assert d["spl"].mean == pytest.approx(12.5)  # 0.5 per success: (1.5 - 1.0) / 4
    assert d["el"].mean == d["el"].lo == d["el"].hi == 0.0  # equal lengths episode by episode


def test_pairing_cancels_what_both_agents_share() -> None:
    """Two agents that fail and succeed on the same episodes differ by exactly 0, whatever the
    spread of each alone; an unpaired reading of their two intervals would overlap widely."""
    rng = np.random.default_rng(0)
    a = random_row(rng, 40, 0.5, seeds=3)
    b = TableRow(a.benchmark, a.finetuned, AgentKey("EmbCLIP-Codebook"), a.lr, a.scores)
    d = paired_difference(a, b, resamples=500)
    assert all(d[k].mean == d[k].lo == d[k].hi == 0.0 for k in KEYS)
    alone = summarize_row(a, resamples=500)["sr"]
    assert alone.hi - alone.lo > 10  # points


def test_paired_difference_refuses_rows_not_scored_alike() -> None:
    a = row({0: [ep(0), ep(1)], 1: [ep(0), ep(1)]})
    with pytest.raises(ValueError, match="same seeds"):
        paired_difference(a, row({0: [ep(0), ep(1)]}))
    with pytest.raises(ValueError, match="seed 1 was scored on other episodes"):
        paired_difference(a, row({0: [ep(0), ep(1)], 1: [ep(0), ep(2)]}))


def test_the_table_pairs_each_codebook_row_with_its_embclip_twin() -> None:
    rng = np.random.default_rng(1)
    base = random_row(rng, 30, 0.3, seeds=2)
    cb = random_row(rng, 30, 0.6, seeds=2, model="EmbCLIP-Codebook")
    # no EmbCLIP [seg_cnn] row: no pair
    other = random_row(rng, 30, 0.6, seeds=2, model="EmbCLIP-Codebook [seg_cnn]")
    t = build_table([base, cb, other], resamples=300)
    (d,) = t.differences
    assert (d.model, d.baseline, d.episodes) == ("EmbCLIP-Codebook", "EmbCLIP", 60)
    want = paired_difference(base, cb, resamples=300)
    assert all(d.cells[k].stat == want[k] for k in KEYS)
    md, latex, doc = to_markdown(t), to_latex(t), json.loads(to_json(t))
    sr = d.cells["sr"]
    # Two recipes in one table (the paper's, and [seg_cnn]): short names tagged R1, R2, each tag's recipe once below.
    assert (
        f"| sapien-scenes | Adaptation Module | EmbCLIP-Codebook − EmbCLIP (R1) | {sr.mean} [{sr.lo}, {sr.hi}] |"
        in md
    )
    assert "R1: the paper’s recipe" in md and "R2: [seg_cnn]" in md
    assert f"EmbCLIP-Codebook $-$ EmbCLIP (R1) & {sr.mean} {{\\scriptsize [{sr.lo}, {sr.hi}]}}" in latex
    assert doc["differences"][0]["cells"]["sr"] == {
        "mean": float(sr.mean),
        "lo": float(sr.lo),
        "hi": float(sr.hi),
    }
    assert build_table([base, other]).differences == ()


def test_a_pair_of_labelled_twins_writes_what_they_share_once() -> None:
    rng = np.random.default_rng(2)
    switches = " [sem_cnn] + DAgger {lr=0.001, lr_schedule=1001472:0.0001}"
    base = random_row(rng, 20, 0.3, seeds=1, model="EmbCLIP" + switches)
    cb = random_row(rng, 20, 0.5, seeds=1, model="EmbCLIP-Codebook" + switches)
    t = build_table([base, cb], resamples=100)
    (d,) = t.differences
    # the JSON keeps both whole
    assert (d.model, d.baseline) == (
        "EmbCLIP-Codebook" + switches,
        "EmbCLIP" + switches,
    )
    # One recipe in the table: the cells are the paper's names, the recipe is stated once below.
    assert "| Adaptation Module | EmbCLIP-Codebook − EmbCLIP |" in to_markdown(t)
    assert f"Recipe of every row: {switches.strip()}" in to_markdown(t)
    assert "EmbCLIP-Codebook $-$ EmbCLIP &" in to_latex(
        t
    ) and "Recipe of every row: [sem\\_cnn] + DAgger \\{lr=0.001" in to_latex(t)


def test_the_html_table_carries_the_jsons_numbers_and_escapes_its_labels() -> None:
    """`transfer report`'s table: every number cell of the rows and the paired differences carries its
    key and mean as the JSON has them, the best mean bold, and labels are escaped, not markup."""
    import re

    from transfer.report.table import to_html

    rng = np.random.default_rng(3)
    switches = " [sem_cnn] + DAgger {lr=0.001, a<b}"
    t = build_table(
        [
            random_row(rng, 20, 0.3, seeds=1, model="EmbCLIP" + switches),
            random_row(rng, 20, 0.6, seeds=1, model="EmbCLIP-Codebook" + switches),
        ],
        resamples=100,
    )
    page, doc = to_html(t), json.loads(to_json(t))
    for kind, want in (("row", doc["rows"]), ("difference", doc["differences"])):
        got = [
            {k: float(v) for k, v in re.findall(r'data-key="(\w+)" data-mean="([^"]+)"', tr)}
            for tr in re.findall(rf'<tr class="{kind}">(.*?)</tr>', page)
        ]
        assert got == [{k: c["mean"] for k, c in w["cells"].items()} for w in want] and got, kind
    best = next(c for c in t.rows[1].cells.values() if c.best)
    assert f"<b>{best.mean}</b>" in page
    assert "a&lt;b" in page and "a<b" not in page


def _goal(e: EpisodeScore, goal: str) -> EpisodeScore:
    return EpisodeScore(e.episode, e.success, e.length, e.spl, e.sel, e.invalid, e.curvature, goal)


@pytest.mark.fast
def test_split_by_goal_gives_each_goal_its_own_rows_and_paired_differences() -> None:
    """Episodes 0-2 seek a Bed and 3-4 a Sofa (seed 0); seed 1 drew only Beds. The Bed rows keep
    both seeds, the Sofa rows seed 0 alone; each goal's codebook row pairs with its EmbCLIP twin."""
    goals = {0: "Bed", 1: "Bed", 2: "Bed", 3: "Sofa", 4: "Sofa"}
    a_ok = {0: [True, False, False, True, False], 1: [False, False, True]}
    b_ok = {0: [True, True, False, True, True], 1: [True, False, True]}
    a = row({s: [_goal(ep(i, ok), goals[i]) for i, ok in enumerate(oks)] for s, oks in a_ok.items()})
    b = row(
        {s: [_goal(ep(i, ok), goals[i]) for i, ok in enumerate(oks)] for s, oks in b_ok.items()},
        model="EmbCLIP-Codebook",
    )
    split = split_by_goal([a, b])
    assert [(r.benchmark, r.model, sorted(r.scores)) for r in split] == [
        ("sapien-scenes: Bed", "EmbCLIP", [0, 1]),
        ("sapien-scenes: Bed", "EmbCLIP-Codebook", [0, 1]),
        ("sapien-scenes: Sofa", "EmbCLIP", [0]),
        ("sapien-scenes: Sofa", "EmbCLIP-Codebook", [0]),
    ]
    t = build_table(split, resamples=2000)
    sr = {(r.benchmark, r.model): r.cells["sr"].stat.mean for r in t.rows}
    # episode 0 of seed 0 and episode 2 of seed 1
    assert sr[("sapien-scenes: Bed", "EmbCLIP")] == pytest.approx(100 * 2 / 6)
    assert sr[("sapien-scenes: Sofa", "EmbCLIP-Codebook")] == pytest.approx(100.0)
    diffs = {d.benchmark: (d.episodes, d.cells["sr"].stat.mean) for d in t.differences}
    # episodes 1 (seed 0) and 0 (seed 1) won
    assert diffs["sapien-scenes: Bed"] == (
        6,
        pytest.approx(100 * 2 / 6),
    )
    assert diffs["sapien-scenes: Sofa"] == (2, pytest.approx(50.0))  # episode 4 won
    with pytest.raises(ValueError, match="carry no goal"):
        split_by_goal([row({0: [ep(0)]})])


@pytest.mark.fast
def test_mcnemar_p_on_hand_computed_counts() -> None:
    """3 against 0 discordant episodes: 2 * (1/2)^3 = 0.25; 20 against 10: 2 * P(Bin(30, 1/2) <= 10)
    = 0.0987...; none discordant: 1; equal counts cap at 1."""
    assert mcnemar_p(3, 0) == pytest.approx(0.25) and mcnemar_p(0, 3) == pytest.approx(0.25)
    assert mcnemar_p(20, 10) == pytest.approx(2 * sum(math.comb(30, i) for i in range(11)) / 2**30)
    assert mcnemar_p(20, 10) == pytest.approx(0.0987, abs=1e-4)
    assert mcnemar_p(0, 0) == 1.0 and mcnemar_p(5, 5) == 1.0
    with pytest.raises(ValueError, match=">= 0"):
        mcnemar_p(-1, 2)


@pytest.mark.fast
def test_printed_model_cells_are_short_and_the_recipe_is_stated_once() -> None:
    from transfer.report.table import legend

    long = "EmbCLIP-Codebook [sem_cnn: sem_cnn_60k] + DAgger {lr=0.001, rl_lr=0.0003, lr_schedule=1001472:0.0001, kickstart=1, minibatches=4, teacher=explorer, goal_aux=1.0}"
    key = AgentKey.parse(long)
    assert (key.name, key.recipe) == ("EmbCLIP-Codebook", long.removeprefix("EmbCLIP-Codebook "))
    assert key.label == long
    short = AgentKey.parse("EmbCLIP-Codebook (top-k)")
    assert (short.name, short.recipe) == ("EmbCLIP-Codebook (top-k)", "")
    rng = np.random.default_rng(5)
    rows = [random_row(rng, 10, 0.3, model=m) for m in (long.replace("EmbCLIP-Codebook", "EmbCLIP", 1), long)]
    md = to_markdown(build_table(rows, resamples=50))
    cells = [
        line.split(" | ")[2]
        for line in md.splitlines()
        if line.startswith("| ") and " | " in line and "Benchmark" not in line
    ]
    assert cells and all(len(c) <= 40 for c in cells), cells
    assert md.count("goal_aux=1.0") == 1
    assert legend([key]).lines() == [f"Recipe of every row: {key.recipe}"]


@pytest.mark.fast
def test_rows_pair_by_their_agent_keys_fields_and_labels_read_back_into_the_same_key() -> None:
    """A codebook row pairs with the EmbCLIP row of the same recipe (and privileged bracket), never with
    one whose recipe differs; a label written as text (a shipped agent's provenance) parses back into
    the key that wrote it, the oracle's bracket kept in the printed name."""
    oracle = AgentKey("EmbCLIP-Codebook", "+ DAgger {lr=0.001}", "[semantic_oracle, privileged]")
    assert oracle.label == "EmbCLIP-Codebook [semantic_oracle, privileged] + DAgger {lr=0.001}"
    assert (
        AgentKey.parse(oracle.label) == oracle
        and oracle.name == "EmbCLIP-Codebook [semantic_oracle, privileged]"
    )
    for key in (
        AgentKey("EmbCLIP"),
        AgentKey("EmbCLIP", "[sem_cnn] + DAgger"),
        AgentKey("EmbCLIP-AE", "{lr=1e-4}"),
    ):
        assert AgentKey.parse(key.label) == key
    rng = np.random.default_rng(3)
    base = random_row(rng, 20, 0.4)
    twin = TableRow(base.benchmark, base.finetuned, oracle.twin("EmbCLIP"), base.lr, base.scores)
    other = TableRow(base.benchmark, base.finetuned, AgentKey("EmbCLIP", "{lr=0.01}"), base.lr, base.scores)
    code = TableRow(base.benchmark, base.finetuned, oracle, base.lr, base.scores)
    t = build_table([twin, other, code], resamples=50)
    assert [(d.model_key, d.baseline_key) for d in t.differences] == [(oracle, oracle.twin("EmbCLIP"))]
