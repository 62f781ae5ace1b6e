"""Scoring trained agents: every evaluation runs a split's fixed episode manifest and records
each episode, so later tables pair runs episode by episode.

`eval_run` is `transfer eval --run`: it loads a run's checkpoint, plays manifest episodes
0..N-1 (the agent's sampling seed is separate from the episodes), and stores an `eval` run with
the manifest's digest, its summary, per-episode rows and, for codebook agents, code usage.

Episode i's action sampling is seeded by (seed, i) alone, so the episodes can be played in
parallel processes (`evaluate_policy(workers=...)`) and play the same actions as in one, as long
as torch's kernels give the same logits on one thread as on several (they did here: a test and
benchmarks/eval_throughput.py check it).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

import numpy as np
import torch

from domains.manifest import ManifestEpisode, episode_manifest, manifest_digest
from domains.metrics import EpisodeRecord, summarize
from domains.registry import DomainError, domain_spec
from domains.sim import SimUnavailable
from domains.task import ObjectNavEnv
from transfer.codebook_stats import summarize_usage
from transfer.config import Config, observation_of
from transfer.errors import UserError
from transfer.jobs.episodes import open_env, run_episode
from transfer.learn.policy import EmbCLIPPolicy, build_policy
from transfer.report.events import append_eval
from transfer.report.table import score_from_record
from transfer.runs.checkpoints import load_checkpoint
from transfer.runs.refs import choose_checkpoint, split_ref
from transfer.runs.shipped import resolve_shipped
from transfer.runs.store import RunStore, code_version


class PolicyAgent:
    """A trained policy acting from pixels: samples its actions, keeps its GRU state per episode.

    The env's goal index is mapped to the policy's goal row by name, so an agent trained on the
    16 categories can act in a domain that asks for a subset.
    """

    name = "policy"

    def __init__(self, policy, seed: int = 0) -> None:
        self.policy = policy.eval()
        self.seed = seed
        self._gen = torch.Generator().manual_seed(seed)
        self._rows: list[int] = []
        self._usage_sum: torch.Tensor | None = None  # summed code probabilities over every step
        self._usage_steps = 0

    def seed_episode(self, episode: int) -> None:
        """Sample episode `episode`'s actions from their own stream, whatever was played before."""
        self._gen.manual_seed(episode_sampling_seed(self.seed, episode))

    def reset(self, env: ObjectNavEnv) -> None:
        names = self.policy.goal_names
        self._rows = [names.index(g) for g in env.domain.goal_categories]
        self._hidden = self.policy.initial_hidden(1)
        self._prev = torch.tensor([self.policy.n_actions])
        self._mask = torch.zeros(1)

    @torch.no_grad()
    def act(self, obs: dict, env: ObjectNavEnv) -> int:
        feats = self.policy.encode(torch.from_numpy(obs["rgb"])[None])
        goal = torch.tensor([self._rows[int(obs["goal"])]])
        out = self.policy.act(feats, goal, self._prev, self._hidden, self._mask)
        action = torch.multinomial(
            torch.softmax(out.logits.reshape(1, -1), -1), 1, generator=self._gen
        ).reshape(1)
        self._hidden, self._prev, self._mask = out.hidden, action, torch.ones(1)
        if out.probs is not None:
            p = out.probs.reshape(-1).double()
            self._usage_sum = p if self._usage_sum is None else self._usage_sum + p
            self._usage_steps += 1
        return int(action)

    def usage_total(self) -> tuple[np.ndarray | None, int]:
        """Code probabilities summed over every step acted so far (None without a codebook), and
        the steps: sums, so that parts played apart add up to the whole's mean."""
        return (None if self._usage_sum is None else self._usage_sum.numpy()), self._usage_steps


def load_run_policy(
    store: RunStore, run: str, checkpoint: str = "latest"
) -> tuple[EmbCLIPPolicy, Config, int]:
    """A run's policy at a checkpoint ('latest' or a step)."""
    cfg = Config.model_validate(store.get(run)["config"])
    ck = load_checkpoint(choose_checkpoint(store, run, checkpoint, f"run {run}")["path"])
    policy = build_policy(cfg)
    policy.load_state_dict(ck.model_state)
    return policy, cfg, ck.step


def episode_sampling_seed(seed: int, episode: int) -> int:
    """The seed of episode `episode`'s action sampling under an evaluation seed: one stream per
    (seed, episode), so a split of the manifest over processes samples as one process does."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1, np.uint64)[0] >> 1)


# Processes one evaluation may use, at most one a core. Alone on this 2-core machine, two
# played a warm val evaluation 1.68x as fast as one process in pybullet-houses (40 episodes) and
# 1.30-1.35x in sapien-scenes (20), where one process already spreads rendering over both cores
# (benchmarks/eval_throughput.py; docs/benchmarks.md).
EVAL_WORKERS = 2
# A worker costs a few seconds to start (torch, a renderer, its first frame): 1-2 episodes' worth.
MIN_EPISODES_PER_WORKER = 8


def eval_workers(episodes: int, cpus: int | None = None) -> int:
    """Processes for an evaluation of `episodes`: up to EVAL_WORKERS and `cpus`, each with at
    least MIN_EPISODES_PER_WORKER episodes. `cpus` defaults to this process's torch threads,
    which a sweep sets to its share of the cores, so parallel trials do not oversubscribe them.
    A daemonic process may not start any (multiprocessing forbids it): one."""
    if mp.current_process().daemon:
        return 1
    cores = cpus if cpus is not None else torch.get_num_threads()
    return max(1, min(EVAL_WORKERS, cores, episodes // MIN_EPISODES_PER_WORKER))


@dataclass(frozen=True)
class PolicyEval:
    summary: dict
    records: list[EpisodeRecord]
    digest: str  # of the episode manifest played
    usage: np.ndarray | None  # mean code probabilities (K,), None without a codebook


@dataclass(frozen=True)
class _Played:
    """Manifest episodes first..last-1, as one process played them."""

    manifest: list[ManifestEpisode]  # for the digest
    records: list[EpisodeRecord]
    usage_sum: np.ndarray | None  # code probabilities summed over every step acted
    usage_steps: int
    actions: tuple[str, ...]


def _play(
    policy: EmbCLIPPolicy, domain: str, split: str, resolution: int, seed: int, first: int, last: int
) -> _Played:
    # an oracle's privileged frames
    env = open_env(domain, split, resolution, observation=observation_of(policy.cfg))
    agent = PolicyAgent(policy, seed=seed)
    try:
        manifest = episode_manifest(env, last, first)
        records = []
        for i in range(first, last):
            agent.seed_episode(i)
            records.append(run_episode(env, agent, i))
    finally:
        env.close()
    return _Played(manifest, records, *agent.usage_total(), tuple(env.actions))


_POOLS: dict[int, ProcessPoolExecutor] = {}


def _pool(workers: int) -> ProcessPoolExecutor:
    """Evaluation processes kept for this process's life: each keeps its SPL reference cache
    (domains.task: two A* searches an episode, 0.8 s in pybullet-houses and 2.6 s in sapien-scenes
    when cold, docs/benchmarks.md) and SAPIEN's render system, so a sweep's next trial or a
    curve's next checkpoint finds them warm, as one process would. Spawned, not forked: the
    parent may hold a renderer and torch's thread pool."""
    if workers not in _POOLS:
        _POOLS[workers] = ProcessPoolExecutor(
            workers, mp_context=mp.get_context("spawn"), initializer=_worker_init, initargs=(os.getpid(),)
        )
    return _POOLS[workers]


def _retire(workers: int) -> None:
    """Drop a pool and end its processes now. After an error or an interrupt the other worker may
    still be playing its episodes, and the interpreter would wait for it at exit; 3.11's
    ProcessPoolExecutor has no public call that ends a busy worker, hence its `_processes`."""
    pool = _POOLS.pop(workers, None)
    if pool is None:
        return
    for proc in list(getattr(pool, "_processes", {}).values()):
        proc.terminate()
    pool.shutdown(wait=False, cancel_futures=True)


def _worker_init(parent: int) -> None:
    """An evaluation worker's set-up: one torch thread, as a sweep's parallel trials have (each
    process has a core; threads beyond it only wait on each other), and a watch on its parent."""
    torch.set_num_threads(1)
    threading.Thread(target=_exit_with, args=(parent,), daemon=True).start()


def _exit_with(parent: int) -> None:
    """End this worker once `parent` (the pid that started it) is gone: a killed `transfer eval`
    or sweep trial would otherwise leave it playing the rest of its episodes on a core."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


def evaluate_policy(
    policy: EmbCLIPPolicy,
    domain: str,
    split: str,
    episodes: int,
    resolution: int,
    seed: int = 0,
    workers: int = 1,
) -> PolicyEval:
    """Manifest episodes 0..episodes-1 of a split; `seed` seeds only the agent's action sampling.
    With `workers` > 1 the manifest is cut into that many runs of episodes, each played in its own
    process, with the same seeds as in one."""
    # Workers get the policy pickled to CPU processes: a policy on an accelerator plays here.
    workers = max(1, min(workers, episodes)) if next(policy.parameters()).device.type == "cpu" else 1
    if workers == 1:
        parts = [_play(policy, domain, split, resolution, seed, 0, episodes)]
    else:
        bounds = [episodes * w // workers for w in range(workers + 1)]
        for attempt in (1, 2):
            try:
                futures = [
                    _pool(workers).submit(_play, policy, domain, split, resolution, seed, a, b)
                    for a, b in zip(bounds, bounds[1:])
                ]
                parts = [f.result() for f in futures]
                break
            except BrokenProcessPool:
                # a worker died (killed, out of memory), maybe while idle: once more on a fresh pool
                _retire(workers)
                if attempt == 2:
                    raise
            except BaseException:
                _retire(workers)  # an episode's error or an interrupt: the other part must not play on
                raise
    records = [r for p in parts for r in p.records]
    summary = dict(summarize(records, parts[0].actions))
    sums = [p.usage_sum for p in parts if p.usage_sum is not None]
    usage = np.sum(sums, axis=0) / sum(p.usage_steps for p in parts) if sums else None
    if usage is not None:
        summary.update(summarize_usage(usage))
    return PolicyEval(summary, records, manifest_digest([m for p in parts for m in p.manifest]), usage)


def episode_rows(records: list[EpisodeRecord]) -> list[dict]:
    """Registry rows for manifest episodes 0..n-1 (episode i was drawn by seed i)."""
    rows = []
    for i, r in enumerate(records):
        s = score_from_record(i, r)
        rows.append(
            {
                "episode": i,
                "seed": i,
                "house": r.house,
                "goal": r.goal,
                "success": int(r.success),
                "length": r.length,
                "path_length": r.path_length,
                "shortest_path": r.shortest_path,
                "shortest_length": r.shortest_length,
                "invalid": r.invalid,
                "curvature": s.curvature,
                "spl": s.spl,
                "sel": s.sel,
                "positions": [list(p) for p in r.positions],
                "actions": list(r.actions),
            }
        )
    return rows


def check_goals_known(policy: EmbCLIPPolicy, run: str, domain: str) -> None:
    """A policy can be scored in a domain only if it has an embedding row for each of its goals."""
    try:
        missing = [g for g in domain_spec(domain).goal_categories if g not in policy.goal_names]
    except (DomainError, SimUnavailable) as e:
        raise UserError(str(e)) from None
    if missing:
        raise UserError(
            f"run {run} knows no goal {', '.join(missing)} of {domain}; adapt it first (its goals: {', '.join(policy.goal_names)})"
        )


def record_eval(
    store: RunStore,
    run: str,
    step: int,
    policy: EmbCLIPPolicy,
    domain: str,
    split: str,
    episodes: int,
    resolution: int,
    seed: int = 0,
    workers: int | None = None,
) -> tuple[str, dict]:
    """Evaluate `policy` (run `run` at checkpoint `step`) and store it as an eval run; returns
    (id, summary). `workers` processes play it (None: `eval_workers(episodes)`); the number is
    not part of the eval's config, since it plays the same episodes the same way."""
    if episodes < 1:
        raise UserError(f"episodes must be at least 1, got {episodes}")
    if seed < 0:
        raise UserError(f"seed must be at least 0, got {seed}")
    check_goals_known(policy, run, domain)
    config = {
        "run": run,
        "checkpoint": step,
        "domain": domain,
        "split": split,
        "episodes": episodes,
        "seed": seed,
    }
    eval_id = store.create_run("eval", config, seed, parent=run)
    try:
        result = evaluate_policy(
            policy,
            domain,
            split,
            episodes,
            resolution,
            seed,
            eval_workers(episodes) if workers is None else workers,
        )
        store.add_episodes(eval_id, episode_rows(result.records))
        summary = {**result.summary, "manifest": result.digest}
        if result.usage is not None:
            summary["codebook/usage"] = [float(u) for u in result.usage]
    except BaseException as e:
        store.fail(eval_id, f"{type(e).__name__}: {e}".splitlines()[0])
        raise
    store.finish(eval_id, summary)
    append_eval(store, run, step, domain, split, summary)  # the scored run's TensorBoard view
    return eval_id, summary


def stored_eval(
    store: RunStore, run: str, step: int, domain: str, split: str, episodes: int, seed: int
) -> str | None:
    """A finished evaluation of exactly this (run, checkpoint, domain, split, episodes, seed) made
    by this code version, if the registry holds one (the oldest). With the manifest fixed and the
    seed seeding only the action sampling, playing it again gives the same episodes: a second
    sweep of one source (another --freeze) re-reads the zero-shot score instead. Never from an
    uncommitted tree (`-dirty` names any edit, so two different ones would match) or an unknown version."""
    version = code_version()
    if version == "unknown" or version.endswith("-dirty"):
        return None
    config = {
        "run": run,
        "checkpoint": step,
        "domain": domain,
        "split": split,
        "episodes": episodes,
        "seed": seed,
    }
    for row in store.list_runs("eval"):
        if (
            row["status"] == "finished"
            and row["parent"] == run
            and row["config"] == config
            and row["code_version"] == version
        ):
            return row["id"]
    return None


def eval_run(
    run: str,
    store: RunStore,
    domain: str | None,
    split: str,
    episodes: int,
    checkpoint: str = "latest",
    seed: int = 0,
) -> tuple[str, dict]:
    """`transfer eval --run`: a run's checkpoint on manifest episodes, recorded as an eval run.
    `--run RUN:STEP` names the step as `adapt --from` and `sweep --from` do; with `--checkpoint`
    as well, the two must agree."""
    run, step_ref = split_ref(resolve_shipped(store, run))
    if step_ref:
        if checkpoint not in ("latest", step_ref):
            raise UserError(f"--run {run}:{step_ref} and --checkpoint {checkpoint} name two steps; give one")
        checkpoint = step_ref
    policy, cfg, step = load_run_policy(store, run, checkpoint)
    return record_eval(
        store, run, step, policy, domain or cfg.domain.name, split, episodes, cfg.domain.resolution, seed
    )
