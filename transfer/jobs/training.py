"""Training runs end to end: config -> policy, samplers, trainer -> registry rows and checkpoints.

The CLI's `pretrain` and `resume` land here (through transfer.api); adaptation trains with `train_run`. Every run is
a row in the registry from its first step; a failure marks it failed, a kill leaves a pid that
the registry marks crashed on its next read, and `resume` continues from the newest complete
checkpoint.

With several ranks (torchrun, or `--nproc`; see transfer.learn.ppo.distributed) every rank runs these
functions alike; rank 0 alone opens the registry, writes rows, metrics and checkpoints, and
tells the others what they need (the run id, the checkpoint to resume from) by broadcast.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path

import torch

from adapters.freeze import FreezePlan, freeze_guard
from domains.registry import DomainError, check_split, domain_spec, make_env
from domains.task import EpisodeOptions
from transfer.config import Config, bottleneck_of, load_config, merge_trees, observation_of, pretrain_recipe
from transfer.errors import RunInterrupted, UserError
from transfer.jobs.evaluation import record_eval
from transfer.learn.policy import EmbCLIPPolicy, build_policy
from transfer.learn.ppo import distributed
from transfer.learn.ppo.sampler import Sampler
from transfer.learn.ppo.trainer import RANK_SEED_STRIDE, Trainer, UpdateStats
from transfer.report.events import RunEvents, open_events
from transfer.requests import stored_groups
from transfer.runs.checkpoints import Checkpoint, load_checkpoint, save_checkpoint
from transfer.runs.folders import CheckpointError, checkpoint_dir
from transfer.runs.refs import branch_checkpoint, run_of
from transfer.runs.retention import prune
from transfer.runs.store import RunStore


def env_factory(cfg: Config, split: str | None = None) -> Callable[[], object]:
    """The training envs' factory for a config (sampler workers call it): its domain, frame size, house reuse and reward."""
    d, r = cfg.domain, cfg.domain.reward
    # The run's config, not the domain's built-in default (the paper's), says what the training reward is.
    reward = r.to_reward()
    return functools.partial(
        make_env,
        d.name,
        split or d.split,
        resolution=d.resolution,
        reward=reward,
        observation=observation_of(cfg.model),
        episodes=EpisodeOptions(
            episodes_per_house=d.episodes_per_house,
            min_steps_per_house=d.min_steps_per_house,
            failed_done_ends=d.failed_done_ends,
            material_randomization=d.material_randomization,
        ),
    )


OnUpdate = Callable[[UpdateStats], None]


def resolve_config(
    domain: str,
    model: str,
    preset: str | None,
    config_path: Path | None,
    overrides: list[str],
    paper: bool = False,
) -> Config:
    """A pretrain run's config: the preset's learned recipe (none with `paper`), the preset, the file, then overrides."""
    mine = {"domain": {"name": domain}, "model": {"bottleneck": bottleneck_of(model)}}
    cfg = load_config(preset, config_path, overrides, base=merge_trees(pretrain_recipe(preset, paper), mine))
    # An rl_lr the user asked for (file or --set) that no warm-up reads would change nothing, silently.
    # Not a Config check: stored adaptation configs carry their source's rl_lr, and a recipe's rl_lr
    # is fine to leave unread when its warm-up is turned off.
    if (
        cfg.ppo.imitation_steps == 0
        and load_config(preset, config_path, overrides, base=mine).ppo.rl_lr is not None
    ):
        raise UserError(
            f"ppo.rl_lr={cfg.ppo.rl_lr:g} is PPO's lr after an imitation warm-up, and this run has none (ppo.imitation_steps=0); "
            "allowed: ppo.lr, or ppo.lr_schedule=[[STEP, LR]] for a later lr"
        )
    try:
        spec = domain_spec(cfg.domain.name, cfg.domain.resolution)
        check_split(spec, cfg.domain.split)
    except DomainError as e:
        raise UserError(str(e)) from None
    return cfg


def check_scale_out(cfg: Config, world: int | None = None) -> None:
    """What ranks need of a config, checked before any row exists: a device, and envs the world size divides."""
    distributed.resolve_device(cfg.run.device)
    distributed.shard(cfg.ppo.num_envs, cfg.ppo.workers, world)


def pretrain(
    cfg: Config,
    store: RunStore | None,
    on_update: OnUpdate | None = None,
    on_start: Callable[[str], None] | None = None,
    branch: str | None = None,
) -> str:
    """Train a new run; returns its id. Bad config fails before any row is written.

    `branch` (`RUN[:STEP]`) starts it from that pretrain run's checkpoint: weights, optimiser,
    step counters, sampling generator and goal-in-view head, as a resume would, under this
    config. Two branches of one checkpoint share everything before it, so a switch that acts
    only later (ppo.rl_lr, or anything after an imitation warm-up's end) is compared on the
    very same warm-up.

    `store`: the registry, on rank 0 (the others pass None: the registry is rank 0's)."""
    try:
        distributed.setup(cfg.run.dist_timeout_s, cfg.run.device)  # a no-op outside torchrun / --nproc
        check_scale_out(cfg)
        policy = build_policy(cfg)  # a missing backbone file fails here, before the run exists
        run = None
        start: Path | None = None
        if distributed.is_main():
            store = main_store(store)
            store.file()  # refused for :memory: before the run's row, not after its envs are built
            config = cfg.model_dump(mode="json")
            began = None
            if branch is not None:
                began = branch_checkpoint(store, branch, config["model"], cfg.ppo.total_steps)
                start = Path(began["path"])
            run = store.create_run(
                "pretrain",
                config,
                cfg.run.seed,
                parent=run_of(branch) if branch else None,
                parent_step=None if began is None else began["step"],
            )
            if on_start:
                on_start(run)
        start = distributed.broadcast_object(start)
        return train_run(store if distributed.is_main() else None, run, cfg, policy, start, on_update)
    finally:
        distributed.shutdown()


def main_store(store: RunStore | None) -> RunStore:
    """Rank 0's registry: every job that writes runs is handed one there (the others get None)."""
    if store is None:
        raise UserError("rank 0 needs the registry; allowed: a --db registry on rank 0")
    return store


def check_resume(run: str, store: RunStore, world: int | None = None) -> dict:
    """The row of a run that can be resumed (on `world` ranks); UserError otherwise."""
    row = store.get(run)
    if row["status"] == "finished":
        raise UserError(f"run {run} is finished; nothing to resume")
    if row["status"] == "running":
        raise UserError(f"run {run} is still running (pid {row['pid']}); resume it after it stops")
    if row["kind"] == "adapt" and store.latest_checkpoint(run) is None:
        # A pretrain run with no checkpoint starts again from its seed; an adaptation would start
        # from untrained weights, not the source's, and still be labelled an adaptation of it.
        raise UserError(
            f"run {run}: an adaptation stopped before its first checkpoint, so there is nothing to resume; "
            "allowed: its `transfer adapt` command again (a new run), or `transfer sweep` again for a sweep's trial"
        )
    check_scale_out(Config.model_validate(row["config"]), world)
    return row


def _reopen(run: str, store: RunStore) -> tuple[dict, Path | None]:
    row = check_resume(run, store)
    latest = store.latest_checkpoint(run)
    store.reopen(run)
    return row["config"], Path(latest["path"]) if latest else None


def resume(run: str, store: RunStore | None, on_update: OnUpdate | None = None) -> str:
    """Continue a crashed or failed run from its newest complete checkpoint (on every rank of this launch).
    `store`: the registry, on rank 0 (the others pass None)."""
    try:
        distributed.setup()
        found, error = None, None
        if distributed.is_main():
            try:
                found = _reopen(run, main_store(store))
            except UserError as e:
                error = str(e)
        # the others read the config and checkpoint rank 0 found
        found, error = distributed.broadcast_object((found, error))
        if error:
            raise UserError(error)
        cfg, start = Config.model_validate(found[0]), found[1]
        distributed.setup(cfg.run.dist_timeout_s, cfg.run.device)
        policy, after = build_policy(cfg), None
        if cfg.adapt is not None:
            # An adaptation resumes under its own freeze plan, checked bit for bit against the checkpoint it resumes from.
            if start is not None and (ck := read_on_main(start)) is not None:
                policy.load_state_dict(ck.model_state)
            distributed.broadcast_parameters(policy)  # rank 0 read the checkpoint; the others get its weights
            after = freeze_guard(
                policy,
                policy.parameter_groups(),
                FreezePlan(*stored_groups(cfg.adapt.frozen, cfg.adapt.trainable)),
            )
        return train_run(
            store if distributed.is_main() else None, run, cfg, policy, start, on_update, after=after
        )
    finally:
        distributed.shutdown()


def read_on_main(start: Path) -> Checkpoint | None:
    """The checkpoint `start`, read on rank 0 (None on the others), called by every rank at once: a
    checkpoint that fails its check there is the same one-line error on every rank, not rank 0's
    error while the others wait in the next collective until it times out."""
    ck, error = None, None
    if distributed.is_main():
        try:
            ck = load_checkpoint(start)
        except CheckpointError as e:
            error = str(e)
    error = distributed.broadcast_object(error)
    if error is not None:
        raise CheckpointError(error)
    return ck


def train_run(
    store: RunStore | None,
    run: str | None,
    cfg: Config,
    policy: EmbCLIPPolicy,
    start: Path | None,
    on_update: OnUpdate | None,
    after: Callable[[], dict] | None = None,
) -> str:
    """Train `run` to cfg.ppo.total_steps; `after` checks the trained policy (and adds to the summary).

    On every rank of a distributed run: rank 0 passes its store and run, the others None (they
    learn the run id here). Only rank 0 writes; checkpoints are taken on every rank alike.
    """
    run = distributed.broadcast_object(run)
    sampler = None
    trainer: Trainer | None = None
    events: RunEvents | None = None
    try:
        envs, first_env, workers = distributed.shard(cfg.ppo.num_envs, cfg.ppo.workers)
        policy.to(distributed.resolve_device(cfg.run.device))
        if distributed.world_size() > 1:
            # dropout masks differ across ranks
            torch.manual_seed(cfg.run.seed + RANK_SEED_STRIDE * distributed.rank())
        # A resumed run's envs start on fresh episodes, not on replays of those before the kill.
        sampler = Sampler(
            env_factory(cfg),
            envs,
            workers,
            cfg.run.seed + (0 if start is None else 7919),
            first_env=first_env,
            teacher=cfg.ppo.teacher,
        )
        trainer = Trainer(cfg, policy, sampler)
        if start is not None:
            # Rank 0 reads its checkpoint and sends the rest what it holds: another node needs
            # neither the registry nor its folders (no shared file system).
            ck = read_on_main(start)
            if ck is not None:
                policy.load_state_dict(ck.model_state)
            extra, optimizer = distributed.broadcast_object(
                (ck.extra, ck.optimizer_state) if ck is not None else None
            )
            trainer.load_state(extra, optimizer)
        distributed.broadcast_parameters(policy)  # rank 0's weights everywhere, checksums compared
        every = cfg.run.checkpoint_every
        next_save = (trainer.step // every + 1) * every
        saved_at = trainer.step if start is not None else -1
        folder = checkpoint_dir(store.file(), run) if store is not None else None
        # The run's TensorBoard view, written by rank 0 beside the registry (transfer.report.events).
        events = (
            open_events(store, run, trainer.step if start is not None else None)
            if store is not None
            else None
        )

        def save(metrics: dict[str, float]) -> None:
            nonlocal saved_at
            extra = trainer.state()  # gathers every rank's sampling RNG
            distributed.verify_identical(policy)  # a checkpoint stands for every rank
            if store is not None and folder is not None:  # rank 0 writes (folder: set with store)
                path = save_checkpoint(
                    folder,
                    trainer.step,
                    policy.state_dict(),
                    trainer.opt.state_dict(),
                    cfg.model_dump(mode="json"),
                    extra,
                )
                store.add_checkpoint(run, trainer.step, path, metrics)
                prune(store, run, cfg.run.keep_checkpoints)
                if events is not None:
                    events.flush()  # on disk up to the checkpoint a resume starts from, at least
            saved_at = trainer.step

        def step(stats: UpdateStats) -> None:
            nonlocal next_save
            if store is not None and stats.update % cfg.run.log_every == 0:
                store.log_metrics(run, stats.step, stats.metrics)
                if events is not None:
                    events.scalars(stats.step, stats.metrics)
            if stats.step >= next_save:
                save(stats.metrics)
                next_save = (stats.step // every + 1) * every
            if on_update:
                on_update(stats)

        trainer.run(cfg.ppo.total_steps, step)
        if saved_at != trainer.step:
            save(distributed.allreduce_metrics(trainer.episode_metrics()))
        sampler.close()
        sampler = None
        policy.to("cpu")  # evaluation and the caller's checks read CPU tensors
        # on every rank: the summary covers all
        episodes = distributed.allreduce_metrics(trainer.episode_metrics())
        if store is not None:
            summary = {"steps": trainer.step, **episodes, **(after() if after else {})}
            if cfg.run.eval_episodes:
                eval_id, scores = record_eval(
                    store,
                    run,
                    trainer.step,
                    policy,
                    cfg.domain.name,
                    "val",
                    cfg.run.eval_episodes,
                    cfg.domain.resolution,
                )
                summary.update(
                    {
                        f"val/{k}": v
                        for k, v in scores.items()
                        if isinstance(v, float | int) and k != "episodes"
                    },
                    val_eval=eval_id,
                )
            store.finish(run, summary)
        return run
    except KeyboardInterrupt:
        reached = trainer.step if trainer is not None else 0
        latest = store.latest_checkpoint(run) if store is not None else None
        if store is not None:
            store.fail(run, f"interrupted at step {reached}")
        where = store.path if store is not None else None
        raise RunInterrupted(run, reached, latest["step"] if latest else None, where) from None
    except BaseException as e:
        if store is not None:
            store.fail(run, f"{type(e).__name__}: {e}".splitlines()[0])
        raise
    finally:
        if events is not None:
            events.close()
        if sampler is not None:
            sampler.close()
