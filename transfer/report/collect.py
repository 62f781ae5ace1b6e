"""From registry rows to what tables and plots draw: table rows per sweep or eval run, curves,
code usage. Reads only; every number comes from the SQLite file.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from transfer.config import (
    PAPER_ADAPT_SCHEDULE,
    ModelConfig,
    PPOConfig,
    RewardConfig,
    is_oracle,
    other_weights,
    paper_name,
    rollout_start_at,
)
from transfer.errors import UserError
from transfer.metric_names import TRAIN_SR
from transfer.report.table import AgentKey, EpisodeScore, TableRow
from transfer.requests import stored_groups
from transfer.runs.refs import branch_lineage, run_of
from transfer.runs.store import RunStore
from transfer.runs.sweeps import sweep_row, trials

# The label of a run trained with the plain value error (ppo.value_clip false), not the paper's clipped one.
UNCLIPPED = "value_clip=False"


def finetuned_label(trainable: list[str] | tuple[str, ...], frozen: list[str] | tuple[str, ...] = ()) -> str:
    """The paper's row names: only the adaptation module (with the codebook's scorer, the caption's
    reading; "scorer frozen" names the text's), or everything but the backbone. A run adapted before
    the scorer had a group of its own trained it with the adaptation module (requests.stored_groups)."""
    t = set(stored_groups(frozen, trainable)[1])
    if t == {"adaptation", "scorer"}:
        return "Adaptation Module"
    if t == {"adaptation"}:
        return "Adaptation Module (scorer frozen)"
    if t >= {"adaptation", "scorer", "codebook", "policy"}:
        return "Entire Model" + (" + backbone" if "backbone" in t else "")
    return " + ".join(sorted(t)) or "nothing"


def adaptation_switches(cfg: dict) -> list[str]:
    """`key=value` for the switches an adaptation run (its own config) trained with beyond the paper's
    RL alone: an imitation warm-up, kickstarting, their teacher, a goal-in-view loss, an lr schedule,
    a PPO schedule (rollout length, minibatches) other than the paper's adaptation schedule, and the
    plain value loss where the paper's is clipped. Its lr
    is the row's LR column and what its source did is the model's label; other PPO settings given to
    adapt with --set (entropy, ...) are not named here."""
    ppo = cfg.get("ppo", {})
    out = [f"imitation_steps={ppo['imitation_steps']}"] if ppo.get("imitation_steps", 0) else []
    if ppo.get("kickstart_coef", 0):
        out.append(f"kickstart={ppo['kickstart_coef']:g}")
    if out:
        out.append(f"teacher={ppo.get('teacher', PPOConfig.model_fields['teacher'].default)}")
    if ppo.get("goal_aux_coef", 0):
        out.append(f"goal_aux={ppo['goal_aux_coef']}")
    if ppo.get("lr_schedule"):  # the LR column is then only where the lr starts
        out.append(_schedule_label(ppo))
    if not ppo.get("value_clip", PPOConfig.model_fields["value_clip"].default):
        out.append(UNCLIPPED)
    # The PPO schedule, where it is not the paper's adaptation schedule (rollouts of 128, one
    # minibatch). An adaptation made before the schedule was its own inherited its source's
    # stages: its stored config says which, and it is named here like any other.
    stages = [list(s) for s in ppo.get("rollout_stages") or PPOConfig.model_fields["rollout_stages"].default]
    if stages != PAPER_ADAPT_SCHEDULE["rollout_stages"]:
        out.append("rollout=" + ",".join(f"{n}:{steps}" if steps else str(n) for n, steps in stages))
    minibatches = ppo.get("minibatches", PPOConfig.model_fields["minibatches"].default)
    if minibatches != PAPER_ADAPT_SCHEDULE["minibatches"]:
        out.append(f"minibatches={minibatches}")
    return out


def effective_schedule(ppo: dict) -> list[tuple[int, float]]:
    """A config's lr_schedule as the updates see it: each pair at the start of the first rollout
    at or after its step (where the trainer applies it), a later pair at one start winning. So
    two runs that changed the same updates' lr, one by a schedule pair and one by a branch at
    the next checkpoint, read alike and pair in a table."""
    stages = ppo.get("rollout_stages") or PPOConfig.model_fields["rollout_stages"].default
    num_envs = int(ppo.get("num_envs", PPOConfig.model_fields["num_envs"].default))
    starts: dict[int, float] = {}
    for step, lr in ppo.get("lr_schedule") or []:
        starts[rollout_start_at(stages, num_envs, int(step))] = float(lr)
    return sorted(starts.items())


def _schedule_label(ppo: dict) -> str:
    return "lr_schedule=" + ";".join(f"{step}:{lr:g}" for step, lr in effective_schedule(ppo))


def adapted_label(cfg: dict) -> str:
    """An adaptation run's row name: its fine-tuned parts, plus its switches that are not the paper's,
    so that a kickstarted adaptation never shares a row (or pools as seeds) with an RL-alone one."""
    switches = adaptation_switches(cfg)
    return finetuned_label(cfg["adapt"]["trainable"], cfg["adapt"].get("frozen", ())) + (
        f" {{{', '.join(switches)}}}" if switches else ""
    )


def agent_key(cfg: dict) -> AgentKey:
    """The paper's model name, plus how it was pretrained where that is not the paper's way, so
    that runs with another backbone or an imitation warm-up never share a row (or pool as seeds)
    with the default ones. `cfg` is a pretrain run's config."""
    parts, privileged = [], ""
    if cfg["model"].get("backbone", "random_cnn") != "random_cnn":
        # A weights file other than the backbone's default is another backbone as far as results go.
        weights = other_weights(cfg["model"])
        bracket = f"[{cfg['model']['backbone']}{f': {weights}' if weights else ''}{', privileged' if is_oracle(cfg) else ''}]"
        if is_oracle(cfg):
            privileged = bracket
        else:
            parts.append(bracket)
    if cfg["ppo"].get("imitation_steps", 0) > 0:
        parts.append("+ DAgger")
    if switches := lever_switches(cfg):
        parts.append(f"{{{', '.join(switches)}}}")
    return AgentKey(paper_name(cfg["model"]["bottleneck"]), " ".join(parts), privileged)


def agent_label(cfg: dict) -> str:
    """`agent_key`'s full label, as a shipped agent's provenance and the curves' legends print it."""
    return agent_key(cfg).label


def _ppo_lr_at(ppo: dict, step: int, warm: bool) -> float:
    """The lr a PPO rollout beginning at `step` trains at under this config: `rl_lr` after a
    warm-up (`warm`) where set, else `lr`, then the last schedule pair at or before `step`."""
    lr = (
        ppo["rl_lr"]
        if warm and ppo.get("rl_lr") is not None
        else ppo.get("lr", PPOConfig.model_fields["lr"].default)
    )
    for at, value in ppo.get("lr_schedule") or []:
        if at <= step:
            lr = value
    return float(lr)


def lineage_config(stages: list[tuple[dict, int]]) -> dict:
    """One config that gives every PPO update the lr a chain of branched runs gave it. `stages` is
    (config, the step it began at), oldest first, the first at 0.

    The warm-up (`imitation_steps`, and `lr` during it) is the first stage's, where it was trained.
    From its end on, each PPO rollout trains at the lr of the stage training then: the first
    such lr becomes `rl_lr` (or `lr` without a warm-up), and each later change a `lr_schedule`
    pair at the step it took effect (a branch's start, or a pair of the stage training then). A
    pair within the warm-up only sets where PPO starts. Other switches are the last stage's."""
    *_, (last, _) = stages
    first = stages[0][0]["ppo"]
    warm_steps = int(first.get("imitation_steps", 0) or 0)
    warm = warm_steps > 0

    def at(step: int) -> float:
        cfg = next(c for c, began in reversed(stages) if began <= step)
        return _ppo_lr_at(cfg["ppo"], step, warm)

    points = {warm_steps} | {max(began, warm_steps) for _, began in stages}
    points |= {max(int(p), warm_steps) for cfg, _ in stages for p, _ in cfg["ppo"].get("lr_schedule") or []}
    start = at(warm_steps)
    schedule: list[list[float]] = []
    current = start
    for p in sorted(points):
        if (lr := at(p)) != current:
            schedule.append([int(p), lr])
            current = lr
    lr0 = float(first.get("lr", PPOConfig.model_fields["lr"].default))
    ppo = {**last["ppo"], "imitation_steps": warm_steps, "lr_schedule": schedule}
    if warm:  # rl_lr only where PPO's first lr is not the warm-up's, or the first stage named it
        ppo["lr"], ppo["rl_lr"] = lr0, (start if first.get("rl_lr") is not None or start != lr0 else None)
    else:
        ppo["lr"], ppo["rl_lr"] = start, None
    return {**last, "ppo": ppo}


def lever_switches(cfg: dict) -> list[str]:
    """`key=value` for each training switch of a pretrain config that is not the paper's (the reward,
    the task's Done, the curriculum, the lr and its schedule, PPO minibatches, the stop and goal-in-view losses, the codebook temperature), so such agents never
    share a row with the paper's."""
    paper = RewardConfig().model_dump(mode="json")
    reward = {**paper, **cfg.get("domain", {}).get("reward", {})}
    out = [
        f"{k}={reward[k]}"
        for k in paper
        if reward[k] != paper[k] and not (k.startswith("coverage_") and not reward["coverage"])
    ]
    domain = cfg.get("domain", {})
    if domain.get("failed_done_ends", True) is False:
        out.append("failed_done_ends=False")
    if domain.get("curriculum"):
        out.append("curriculum")
    if domain.get("material_randomization", 0):
        out.append(f"materials={domain['material_randomization']:g}")
    model = cfg.get("model", {})
    if (
        model.get("backbone") == "efficientnet_lite0"
    ):  # the encoder's cut and input size, where not the defaults
        for key in ("backbone_input", "backbone_stage"):
            if model.get(key, ModelConfig.model_fields[key].default) != ModelConfig.model_fields[key].default:
                out.append(f"{key}={model[key]}")
    ppo = cfg.get("ppo", {})
    if ppo.get("lr", PPOConfig.model_fields["lr"].default) != PPOConfig.model_fields["lr"].default:
        out.append(f"lr={ppo['lr']:g}")  # the pretraining lr (an adaptation's own lr is its row's LR column)
    if ppo.get("imitation_steps", 0) and ppo.get("rl_lr") is not None:
        out.append(f"rl_lr={ppo['rl_lr']:g}")
    if ppo.get("lr_schedule"):
        out.append(_schedule_label(ppo))
    if ppo.get("kickstart_coef", 0):
        out.append(f"kickstart={ppo['kickstart_coef']:g}")
    # The update-to-data ratio's lever (presets leave it alone; epochs they do set, for speed, so not named).
    if (
        ppo.get("minibatches", PPOConfig.model_fields["minibatches"].default)
        != PPOConfig.model_fields["minibatches"].default
    ):
        out.append(f"minibatches={ppo['minibatches']}")
    paper_teacher = PPOConfig.model_fields["teacher"].default
    if (ppo.get("imitation_steps", 0) or ppo.get("kickstart_coef", 0)) and ppo.get(
        "teacher", paper_teacher
    ) != paper_teacher:
        out.append(f"teacher={ppo['teacher']}")
    if ppo.get("stop_aux_coef", 0):
        out.append(f"stop_aux={ppo['stop_aux_coef']}")
    if ppo.get("goal_aux_coef", 0):
        out.append(f"goal_aux={ppo['goal_aux_coef']}")
    paper_temperature = ModelConfig.model_fields["codebook_temperature"].default
    temperature = cfg.get("model", {}).get("codebook_temperature", paper_temperature)
    if temperature != paper_temperature:
        out.append(f"codebook_temperature={temperature}")
    # Last, so that a label written before this switch was named reads alike once it is added (named_since).
    if not ppo.get("value_clip", PPOConfig.model_fields["value_clip"].default):
        out.append(UNCLIPPED)  # the plain squared value error, not the paper's clipped one
    return out


def named_since(key: AgentKey, cfg: dict) -> AgentKey:
    """`key`, parsed from a label written before the value loss's clip was a named switch, with the
    switch added where `cfg` (the same agent's config, read as stored) trained without it, at the
    end of its switches, where `lever_switches` names it."""
    if cfg.get("ppo", {}).get("value_clip", True) or UNCLIPPED in key.recipe:
        return key
    recipe = (
        key.recipe[:-1] + f", {UNCLIPPED}}}"
        if key.recipe.endswith("}")
        else f"{key.recipe} {{{UNCLIPPED}}}".strip()
    )
    return dataclasses.replace(key, recipe=recipe)


def pretrain_id(store: RunStore, run: str) -> str:
    """The pretrain run behind a run: itself, an eval run's scored run's, or an adapted run's source."""
    row = store.get(run)
    if row["kind"] == "eval":
        row = store.get(row["config"]["run"])
    adapt = row["config"].get("adapt")
    return run_of(adapt["source"]) if adapt else row["id"]


def lineage_stages(store: RunStore, run: str) -> list[tuple[dict, int]]:
    """(config, the step it began at) of a pretrain run and the runs it was branched from, oldest first."""
    chain = branch_lineage(store, run)
    return [(row["config"], 0 if i == 0 else int(chain[i - 1][1] or 0)) for i, (row, _) in enumerate(chain)]


def pretrain_key(store: RunStore, run: str) -> AgentKey:
    """A pretrain run's row key: its own config's, with the lr of any run it was branched from; a
    shipped agent that was branched, as it shipped (its provenance's `model`, made from its whole
    lineage)."""
    row = store.get(run)
    shipped = (row["summary"] or {}).get("shipped")
    if shipped is not None and shipped.get("branched_from"):
        # The stages before it are not in this registry; a switch named since it shipped is read
        # from its own config (every stage of a lineage trained with the same value loss).
        return named_since(AgentKey.parse(str(shipped["model"])), row["config"])
    # An unbranched shipped agent is its own lineage: its key is made from its config by today's
    # rule, as a registry or pack that imported it under an older rule would not say.
    return agent_key(lineage_config(lineage_stages(store, run)))


def pretrain_label(store: RunStore, run: str) -> str:
    return pretrain_key(store, run).label


def model_key(store: RunStore, run: str) -> AgentKey:
    """The key of the pretrain run behind any run (itself, an eval's, an adaptation's source)."""
    return pretrain_key(store, pretrain_id(store, run))


def model_name(store: RunStore, run: str) -> str:
    """`model_key`'s full label."""
    return model_key(store, run).label


def scores(store: RunStore, eval_run: str) -> list[EpisodeScore]:
    return [
        EpisodeScore(
            e["episode"],
            e["success"],
            e["length"],
            e["spl"],
            e["sel"],
            e["invalid"],
            e["curvature"],
            e["goal"],
        )
        for e in store.episodes(eval_run)
    ]


def _row(
    store: RunStore, benchmark: str, finetuned: str, model: AgentKey, lr: float | None, evals: dict[int, str]
) -> tuple[TableRow, set[str]]:
    digests = {store.get(e)["summary"].get("manifest", "?") for e in evals.values()}
    return TableRow(
        benchmark, finetuned, model, lr, {seed: scores(store, e) for seed, e in sorted(evals.items())}
    ), digests


def sweep_config(store: RunStore, sweep: str) -> dict:
    """A finished sweep's spec, best lr and summary."""
    row = sweep_row(store, sweep)
    if row["status"] != "finished":
        raise UserError(
            f"sweep {sweep} is {row['status']}; run its `transfer sweep` command again to finish it"
        )
    return {**row["config"], "best_lr": row["best_lr"], "summary": row["summary"]}


def best_trials(store: RunStore, sweep: str, lr: float) -> list[dict]:
    """A sweep's trials at one learning rate (its best), by seed."""
    return [t for t in trials(store, sweep) if t["lr"] == lr]


def sweep_rows(store: RunStore, sweep: str) -> list[tuple[TableRow, set[str]]]:
    """Zero-shot and adapted (best lr) rows of a finished sweep, test episodes, one entry per seed."""
    cfg = sweep_config(store, sweep)
    source = run_of(cfg["source"])
    model = model_key(store, source)
    trials = best_trials(store, sweep, cfg["best_lr"])
    adapted = store.get(trials[0]["run"])["config"]
    zero = {int(s): e for s, e in cfg["summary"]["zero_shot"].items()}
    return [
        _row(store, cfg["domain"], "Zero-shot", model, None, zero),
        _row(
            store,
            cfg["domain"],
            adapted_label(adapted),
            model,
            cfg["best_lr"],
            {t["seed"]: t["test_eval"] for t in trials},
        ),
    ]


def eval_rows(store: RunStore, runs: list[str]) -> list[tuple[TableRow, set[str]]]:
    """Eval runs grouped into rows by (domain, split, what was trained, model, lr); seeds become the row's seeds."""
    groups: dict[tuple[str, str, AgentKey, float | None], dict[int, str]] = {}
    for run in runs:
        row = store.get(run)
        if row["kind"] != "eval" or row["status"] != "finished":
            raise UserError(
                f"--runs {run}: a {row['status']} {row['kind']} run; allowed: finished eval runs (see `transfer runs --kind eval`)"
            )
        c = row["config"]
        parent = store.get(c["run"])
        adapt = parent["config"].get("adapt")
        trained = (
            adapted_label(parent["config"])
            if adapt
            else ("Pretrained" if c["domain"] == parent["config"]["domain"]["name"] else "Zero-shot")
        )
        lr = parent["config"]["ppo"]["lr"] if adapt else None
        bench = c["domain"] if c["split"] == "test" else f"{c['domain']} ({c['split']})"
        seeds = groups.setdefault((bench, trained, model_key(store, c["run"]), lr), {})
        seeds[row["seed"] if row["seed"] not in seeds else max(seeds) + 1] = run
    return [_row(store, *key, evals) for key, evals in groups.items()]


def table_rows(store: RunStore, sweeps: list[str], runs: list[str]) -> list[TableRow]:
    """Rows of sweeps then eval runs; rows of one benchmark must be scored on one episode manifest."""
    pairs = [p for s in sweeps for p in sweep_rows(store, s)] + eval_rows(store, runs)
    if not pairs:
        raise UserError("nothing to export; give --sweep ID or --runs ID (see `transfer runs`)")
    by_bench: dict[str, set[str]] = {}
    for row, digests in pairs:
        by_bench.setdefault(row.benchmark, set()).update(digests)
    mixed = [b for b, d in by_bench.items() if len(d) > 1]
    if mixed:
        raise UserError(
            f"rows of {', '.join(mixed)} were scored on different episode manifests (different episode counts?); export them separately"
        )
    return paper_order(unique([row for row, _ in pairs]))


def unique(rows: list[TableRow]) -> list[TableRow]:
    """Each row once: the two sweeps of one source (adaptation module, entire model) each bring
    the same zero-shot row, the same evaluations of the same agent."""
    out: list[TableRow] = []
    for row in rows:
        if row not in out:
            out.append(row)
    return out


# the paper's Table 3, top to bottom
PART_ORDER = (
    "Pretrained",
    "Zero-shot",
    "Adaptation Module",
    "Entire Model",
)


def paper_order(rows: list[TableRow]) -> list[TableRow]:
    """Rows by benchmark (as first given), then fine-tuned part as the paper orders them (others
    after, as given), the models of one part together in the order given."""
    benches = list(dict.fromkeys(r.benchmark for r in rows))

    def rank(r: TableRow) -> tuple[int, int]:
        part = next(
            (i for i, p in enumerate(PART_ORDER) if r.finetuned == p or r.finetuned.startswith(p + " ")),
            len(PART_ORDER),
        )
        return benches.index(r.benchmark), part

    return sorted(rows, key=rank)  # stable: ties keep the order given


def curves(
    store: RunStore, runs_by_label: dict[str, list[str]], metric: str = TRAIN_SR
) -> dict[str, dict[int, list[tuple[int, float]]]]:
    """label -> seed -> [(step, value)] from the runs' metric history."""
    out: dict[str, dict[int, list[tuple[int, float]]]] = {}
    for label, runs in runs_by_label.items():
        for run in runs:
            pts = [(m["step"], m["value"]) for m in store.metrics(run, metric) if np.isfinite(m["value"])]
            if pts:
                seeds = out.setdefault(label, {})
                key = store.get(run)["seed"]
                while key in seeds:  # two runs of one seed stay two curves
                    key += 1
                seeds[key] = pts
    return out


def source_usage(store: RunStore, source: dict) -> np.ndarray | None:
    """A pretrain run's code usage in its own domain: from its val evaluation, or, for a shipped
    agent, the usage its provenance brought into the imported run's summary."""
    found = usage(store, source["summary"].get("val_eval"))
    return _usage_in(source["summary"]) if found is None else found


def usage(store: RunStore, eval_run: str | None) -> np.ndarray | None:
    return None if eval_run is None else _usage_in(store.get(eval_run)["summary"])


def _usage_in(summary: dict) -> np.ndarray | None:
    u = summary.get("codebook/usage")
    return None if u is None else np.asarray(u, float)
