"""The PPO loop (recurrent, with GAE): collect a (T, N) rollout, then a few epochs of updates.

Reads top to bottom like CleanRL's: one object holds the optimiser, the sampler and the agent's
running state (GRU state, previous action, episode-start masks); `run` alternates `collect` and
`update` and reports each update through a callback, so files and terminals stay outside.

DD-PPO (several ranks, `transfer.learn.ppo.distributed`): each rank collects its own rollout with its
own samplers and sampling seed; `update` averages gradients over ranks before clipping, so Adam
keeps every rank's parameters bit-identical; advantages are normalised over the whole job's
batch; `step` counts env steps of all ranks; metrics are averaged over ranks.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections import defaultdict, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from transfer.codebook_stats import perplexity
from transfer.config import Config, PPOConfig, rollout_length
from transfer.errors import UserError
from transfer.learn.ppo import distributed
from transfer.learn.ppo.gae import compute_gae
from transfer.learn.ppo.loss import LossCoefs, normalize_advantages, ppo_loss
from transfer.learn.ppo.rollout import Rollout
from transfer.learn.ppo.sampler import STOP_BIT, VIEW_BIT, Sampler
from transfer.learn.ppo.terms import Minibatch, Phase, compose, phase_of, phase_terms
from transfer.metric_names import TRAIN_SR

# rank r samples actions from seed + r * stride (rank 0: the single-process seed)
RANK_SEED_STRIDE = 1_000_003
MIN_ROLLOUT_FRACTION = 0.25  # the straggler rule never cuts a rollout below a quarter (DD-PPO's choice)


@dataclass
class UpdateStats:
    step: int  # env steps so far (all ranks)
    update: int
    rollout_length: int
    fps: float
    metrics: dict[str, float] = field(default_factory=dict)


def phase_lr(ppo: PPOConfig, imitation: bool, start_step: int) -> float:
    """The Adam lr of an update whose rollout began at env step `start_step`: ppo.lr on an imitation
    rollout; on a PPO one, the last ppo.lr_schedule pair at or before `start_step`, else ppo.rl_lr
    when there is a warm-up for it to follow, else ppo.lr. Keyed to the rollout's start, so a
    branch at a checkpoint and a schedule step at that checkpoint give the same updates the same lr."""
    if imitation:
        return ppo.lr
    scheduled = [lr for step, lr in ppo.lr_schedule if step <= start_step]
    if scheduled:
        return scheduled[-1]
    # rl_lr is PPO's lr after a warm-up; without one (an adaptation keeps its source's keys) ppo.lr rules.
    return ppo.rl_lr if ppo.rl_lr is not None and ppo.imitation_steps > 0 else ppo.lr


def curriculum_stage(stages: tuple[tuple[float, float, int], ...], step: int) -> tuple[float, float] | None:
    """The (min, max) start distance of a curriculum at env step `step`; None without one."""
    done = 0
    for lo, hi, steps in stages:
        if steps == 0 or step < done + steps:
            return lo, hi
        done += steps
    return (stages[-1][0], stages[-1][1]) if stages else None


@contextlib.contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with n torch threads (None: unchanged).

    While acting overlaps rendering, a second torch thread only competes with a renderer for
    the same cores: one thread made a 2-worker, 16-env rollout of 128 steps take 5.5 s instead
    of 6.9 s here (2 cores). The update, which runs alone, keeps every thread.
    """
    saved = torch.get_num_threads()
    if n is not None and n != saved:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != saved:
            torch.set_num_threads(saved)


class Trainer:
    def __init__(self, cfg: Config, policy: nn.Module, sampler: Sampler, n_actions: int = 6) -> None:
        self.cfg, self.policy, self.sampler, self.n_actions = cfg, policy, sampler, n_actions
        self.device = next(
            policy.parameters()
        ).device  # the learner's and acting device (the policy is moved first)
        self.params = [p for p in policy.parameters() if p.requires_grad]
        # The goal-in-view head (ppo.goal_aux_coef) is the trainer's, not the agent's: it shapes the
        # goal-conditioned embedding during pretraining and is left behind (checkpoints keep it in
        # their extra state, for resume only).
        self.goal_head: nn.Linear | None = None
        if cfg.ppo.goal_aux_coef > 0:
            # Seeded by the run alone: the same initial head on every DD-PPO rank (the global RNG is
            # seeded per rank), and fork_rng leaves the stream the policy's dropout draws from as it was.
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(cfg.run.seed)
                head = nn.Linear(policy.embed_dim, 1)
            self.goal_head = head.to(self.device)
            self.params += list(self.goal_head.parameters())
        self.opt = torch.optim.Adam(self.params, lr=cfg.ppo.lr, eps=1e-5)
        self.gen = torch.Generator(self.device).manual_seed(
            cfg.run.seed + RANK_SEED_STRIDE * distributed.rank()
        )
        critic = {id(prm) for prm in policy.critic.parameters()}
        # what a critic warm-up leaves alone
        self._not_critic = [prm for prm in self.params if id(prm) not in critic]
        # A frozen encoder's features are computed once, while acting; its frozenness is the freeze plan's (Backbone.trainable).
        self.cache_features = not policy.backbone.trainable
        self.step = 0  # env steps of the whole job (every rank)
        self.updates = 0
        self.last_collected = 0  # env steps of the whole job in the last rollout
        self.collected_fraction = 1.0  # this rank's share of the last rollout's T that it collected
        n = sampler.num_envs
        self._stage: tuple[float, float] | None = None
        self._apply_curriculum()  # before the first reset, so the first episodes follow it too
        if cfg.ppo.stop_aux_coef > 0:
            # the envs then label each state with whether Done would succeed there
            sampler.configure(label_stops=True)
        if cfg.ppo.goal_aux_coef > 0:
            sampler.configure(label_views=True)  # ... and with whether an instance of the goal shows
        rgb, goal = sampler.reset()
        self._rgb, self._goal = self._tensor(rgb), self._tensor(goal)
        self._label = self._tensor(sampler.reset_labels)  # uint8 bits: STOP_BIT, VIEW_BIT
        self._hidden = torch.zeros(n, cfg.model.hidden, device=self.device)
        self._prev = torch.full((n,), n_actions, dtype=torch.long, device=self.device)
        self._mask = torch.zeros(n, device=self.device)
        self._return = torch.zeros(n)
        self.recent: deque[tuple[float, float, float]] = deque(maxlen=100)  # success, return, length
        self._imitated = False  # the last rollout was the expert's
        # The teacher labels PPO's rollouts too: after an imitation warm-up, or from the first step
        # without one (a kickstarted adaptation: transfer.jobs.adaptation).
        self._kickstart = cfg.ppo.kickstart_coef > 0

    # -- acting -------------------------------------------------------------------------

    def _apply_curriculum(self) -> None:
        """Move the samplers to the curriculum's stage for the current step (from their next resets)."""
        stage = curriculum_stage(self.cfg.domain.curriculum, self.step)
        if stage is not None and stage != self._stage:
            self.sampler.configure(min_start_distance=stage[0], max_start_distance=stage[1])
            self._stage = stage

    def _beta(self) -> float:
        """The probability the expert acts in an imitation rollout: 1 at step 0, 0 at the end of the warm-up."""
        return max(0.0, 1.0 - self.step / max(1, self.cfg.ppo.imitation_steps))

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(array).to(self.device)

    def _stop_early(self, steps: int) -> Callable[[int], bool]:
        """The straggler rule: stop at step t once enough ranks finished this rollout (never before a quarter)."""
        needed = distributed.ranks_needed(self.cfg.ppo.sync_fraction)
        if needed is None:
            return lambda t: False
        floor, key = max(1, math.ceil(MIN_ROLLOUT_FRACTION * steps)), f"rollout-{self.updates}"
        return lambda t: t >= floor and distributed.rollouts_finished(key) >= needed

    @torch.no_grad()
    def collect(self, steps: int) -> Rollout:
        """A (steps, N) rollout, acting for one sampler group while the others render.

        Each group (a worker's envs) is stepped asynchronously: the loop waits for group g's
        step t-1, acts for it at t and sends its actions, then moves to group g+1, so the
        policy's forward pass for one group overlaps the rendering of the rest. Per env the
        sequence of observations, actions and GRU states is what a lockstep loop gives; the
        sampling generator is drawn group by group (with one group, as with `workers=0`, in the
        lockstep order exactly).
        """
        n = self.sampler.num_envs
        groups = self.sampler.groups
        obs_shape = (
            (self.policy.backbone.out_channels, 7, 7) if self.cache_features else tuple(self._rgb.shape[1:])
        )
        ro = Rollout.empty(
            steps,
            n,
            obs_shape,
            torch.float32 if self.cache_features else torch.uint8,
            self.cfg.model.hidden,
            self.device,
        )
        ro.hidden0.copy_(self._hidden)
        ro.imitation = self.step < self.cfg.ppo.imitation_steps
        stop = self._stop_early(steps)
        pending = [False] * len(groups)  # group g's last step was sent and not yet received
        with _torch_threads(1 if len(groups) > 1 else None):
            for t in range(steps):
                if stop(t):
                    self._drain(ro, t, groups, pending)
                    ro.collected = t  # rows t.. stay zero: padding the update weighs 0
                    break
                for g, (lo, hi) in enumerate(groups):
                    if pending[g]:
                        self._receive(ro, t - 1, g, lo, hi)
                    self._act(ro, t, g, lo, hi)
                    pending[g] = True
            else:
                self._drain(ro, steps, groups, pending)
        feats = self.policy.encode(self._rgb)
        ro.values[ro.steps] = self.policy.act(
            feats, self._goal, self._prev, self._hidden, self._mask
        ).value.reshape(n)
        self._count_steps(ro, steps)
        return ro

    def _act(self, ro: Rollout, t: int, group: int, lo: int, hi: int) -> None:
        """Choose step t's actions for envs lo:hi and send them to their sampler group."""
        rows = slice(lo, hi)
        feats = self.policy.encode(self._rgb[rows])
        ro.obs[t, rows] = feats if self.cache_features else self._rgb[rows]
        ro.goal[t, rows], ro.prev_action[t, rows], ro.masks[t, rows] = (
            self._goal[rows],
            self._prev[rows],
            self._mask[rows],
        )
        ro.labels[t, rows] = ((self._label[rows] & STOP_BIT) != 0).float()
        ro.views[t, rows] = ((self._label[rows] & VIEW_BIT) != 0).float()
        out = self.policy.act(feats, self._goal[rows], self._prev[rows], self._hidden[rows], self._mask[rows])
        logits = out.logits.reshape(hi - lo, -1)
        action = torch.multinomial(torch.softmax(logits, -1), 1, generator=self.gen).squeeze(1)
        if ro.imitation or self._kickstart:
            # DAgger: the expert labels every visited state; it also acts with probability beta,
            # which falls from 1 to 0 over the warm-up, so the policy learns to recover from
            # the states its own mistakes lead to, not only the expert's. After it, with
            # kickstarting, it labels and never acts. It is asked in a critic warm-up too, whose
            # labels no loss reads: the searching teachers keep per-episode state (rooms visited,
            # the goal seen) that only moves when they are asked.
            ro.expert[t, rows] = self._tensor(self.sampler.expert_actions(group))
        if ro.imitation:
            forced = torch.rand(hi - lo, generator=self.gen, device=self.device) < self._beta()
            action = torch.where(forced, ro.expert[t, rows], action)
        ro.actions[t, rows], ro.values[t, rows] = action, out.value.reshape(hi - lo)
        ro.logp[t, rows] = torch.log_softmax(logits, -1).gather(1, action[:, None]).squeeze(1)
        self._hidden[rows] = out.hidden
        self.sampler.step_async(group, action.cpu().numpy())

    def _receive(self, ro: Rollout, t: int, group: int, lo: int, hi: int) -> None:
        """Record the outcome of step t for envs lo:hi and take their next observations."""
        rows = slice(lo, hi)
        batch = self.sampler.step_wait(group)
        done = self._tensor(batch.done)
        ro.rewards[t, rows], ro.dones[t, rows] = self._tensor(batch.reward), done.float()
        self._track(batch, lo)
        self._rgb[rows], self._goal[rows] = self._tensor(batch.rgb), self._tensor(batch.goal)
        self._label[rows] = self._tensor(batch.label)
        action = ro.actions[t, rows]
        self._prev[rows] = torch.where(done, torch.full_like(action, self.n_actions), action)
        self._mask[rows] = 1.0 - done.float()

    def _drain(self, ro: Rollout, t: int, groups: list[tuple[int, int]], pending: list[bool]) -> None:
        """Receive every group's outstanding step t-1, so the rollout ends with all envs in step."""
        for g, (lo, hi) in enumerate(groups):
            if pending[g]:
                self._receive(ro, t - 1, g, lo, hi)
                pending[g] = False

    def _count_steps(self, ro: Rollout, steps: int) -> None:
        """Add the job's env steps of this rollout to `step` (one all-reduce: the same count on every rank)."""
        if distributed.ranks_needed(self.cfg.ppo.sync_fraction) is not None:
            distributed.finish_rollout(f"rollout-{self.updates}")
        total = int(
            distributed.allreduce_sum(
                torch.tensor([ro.steps * ro.goal.shape[1]], dtype=torch.float64, device=self.device)
            ).item()
        )
        if distributed.ranks_needed(self.cfg.ppo.sync_fraction) is not None:
            # every rank is past it: the all-reduce above waited for all
            distributed.forget_rollout(f"rollout-{self.updates}")
        self.step += total
        self.last_collected, self.collected_fraction = total, ro.steps / steps

    def _track(self, batch, lo: int = 0) -> None:
        """Episode returns and ends of envs lo:lo+len(batch) (one sampler group)."""
        rows = slice(lo, lo + len(batch.reward))
        self._return[rows] += torch.from_numpy(batch.reward)
        for i in np.flatnonzero(batch.done):
            self.recent.append((float(batch.success[i]), float(self._return[lo + i]), float(batch.length[i])))
            self._return[lo + i] = 0.0

    # -- learning -----------------------------------------------------------------------

    def _advantages(self, ro: Rollout) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """GAE over the collected rows; (T, N) advantages and returns, and 0/1 weights when rows are padding."""
        p, t = self.cfg.ppo, ro.steps
        if t == ro.goal.shape[0]:
            return *compute_gae(ro.rewards, ro.values, ro.dones, p.gamma, p.gae_lambda), None
        adv, ret = torch.zeros_like(ro.rewards), torch.zeros_like(ro.rewards)
        adv[:t], ret[:t] = compute_gae(
            ro.rewards[:t], ro.values[: t + 1], ro.dones[:t], p.gamma, p.gae_lambda
        )
        valid = torch.zeros_like(ro.rewards)
        valid[:t] = 1.0
        return adv, ret, valid

    def _critic_only(self, start_step: int) -> bool:
        """Whether a rollout that began at `start_step` falls in the critic warm-up after imitation."""
        p = self.cfg.ppo
        return (
            p.critic_warmup_steps > 0
            and p.imitation_steps <= start_step < p.imitation_steps + p.critic_warmup_steps
        )

    def update(self, ro: Rollout) -> dict[str, float]:
        p = self.cfg.ppo
        began = self.step - self.last_collected  # the env step this rollout started at
        phase = phase_of(ro.imitation, self._critic_only(began))
        terms = phase_terms(phase, p, self._kickstart, self.goal_head)
        adv, ret, valid = self._advantages(ro)
        for group in self.opt.param_groups:  # set every update, so a resumed run gets it from its config
            group["lr"] = phase_lr(p, ro.imitation, began)
        n, world = ro.goal.shape[1], distributed.world_size()
        reduce = distributed.allreduce_sum if world > 1 else None
        coefs = LossCoefs(p.clip, p.value_coef, p.entropy_coef, p.value_clip)
        sums: defaultdict[str, float] = defaultdict(float)
        count = 0
        for _ in range(p.epochs):
            order = torch.randperm(n, generator=self.gen, device=self.device)
            for idx in torch.tensor_split(order, min(p.minibatches, n)):
                mb = ro.envs_slice(idx)
                weights = None if valid is None else valid[:, idx]
                with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=p.bf16):
                    feats = mb["obs"] if self.cache_features else self._encode_seq(mb["obs"])
                    out = self.policy(feats, mb["goal"], mb["prev_action"], mb["hidden0"], mb["masks"])
                logp_all = torch.log_softmax(out.logits.float(), -1)
                new_logp = logp_all.gather(-1, mb["actions"][..., None]).squeeze(-1)
                entropy = -(logp_all.exp() * logp_all).sum(-1)
                # Advantages normalised over the whole job's minibatch (every rank's share), as one process would.
                adv_mb = normalize_advantages(adv[:, idx], weights, reduce)
                stats = ppo_loss(
                    new_logp,
                    mb["logp"],
                    adv_mb,
                    out.value.float(),
                    ret[:, idx],
                    entropy,
                    coefs,
                    weights=weights,
                    old_values=mb["values"],
                )
                batch = Minibatch(
                    logp_all, stats, mb["expert"], mb["labels"], mb["views"], out.conditioned, weights
                )
                total, metrics = compose(terms, batch)
                self.opt.zero_grad(set_to_none=True)
                share = self._loss_share(weights, adv_mb)
                (total if share == 1.0 else total * share).backward()
                if phase is Phase.CRITIC_WARMUP:
                    # Only the critic's head moves: the value loss's gradient through the shared trunk
                    # would change the policy too. Adam skips a parameter whose gradient is None.
                    for prm in self._not_critic:
                        prm.grad = None
                # the job's mean gradient, before clipping: identical bits on every rank
                distributed.allreduce_gradients(self.params)
                metrics["losses/grad_norm"] = float(nn.utils.clip_grad_norm_(self.params, p.max_grad_norm))
                self.opt.step()
                if out.probs is not None:
                    # The mean over the batch in torch; only its K numbers go to transfer.codebook_stats' formula.
                    u = out.probs.detach().reshape(-1, out.probs.shape[-1]).double().mean(0)
                    metrics["codebook/perplexity"] = perplexity(u.cpu().numpy())
                for k, v in metrics.items():
                    sums[k] += v
                count += 1
        self.updates += 1
        mean = {k: v / count for k, v in sums.items()}
        if p.critic_warmup_steps > 0:
            mean["train/critic_only"] = float(phase is Phase.CRITIC_WARMUP)
        return mean

    def _loss_share(self, weights: torch.Tensor | None, adv_mb: torch.Tensor) -> float:
        """This rank's weight in the job's loss, so the averaged gradient is that of the mean over all elements.

        Ranks with equal element counts weigh 1 (the mean of the ranks' means is the job's mean);
        when the straggler rule left ranks with fewer rows, rank r weighs count_r * world / total.
        """
        if distributed.ranks_needed(self.cfg.ppo.sync_fraction) is None:
            return 1.0
        mine = torch.tensor(
            [float(adv_mb.numel()) if weights is None else float(weights.sum())],
            dtype=torch.float64,
            device=self.device,
        )
        total = float(distributed.allreduce_sum(mine).item())
        return float(mine.item()) * distributed.world_size() / total

    def _encode_seq(self, frames: torch.Tensor) -> torch.Tensor:
        t, b = frames.shape[:2]
        return self.policy.encode(frames.reshape(t * b, *frames.shape[2:])).reshape(t, b, -1, 7, 7)

    # -- the loop -------------------------------------------------------------------------

    def episode_metrics(self) -> dict[str, float]:
        if not self.recent:
            return {}
        s, r, length = (float(np.mean(v)) for v in zip(*self.recent))
        return {
            TRAIN_SR: s,
            "train/episode_return": r,
            "train/episode_length": length,
            "train/episodes": float(len(self.recent)),
        }

    def run(self, total_steps: int, on_update: Callable[[UpdateStats], None] | None = None) -> None:
        self.policy.train()
        while self.step < total_steps:
            t0 = time.perf_counter()
            steps = rollout_length(self.cfg.ppo.rollout_stages, self.step)
            self._apply_curriculum()
            if self._imitated and self.step >= self.cfg.ppo.imitation_steps:
                self.recent.clear()  # the rolling SR was the expert-led one: from here on it is the policy's own
            beta = self._beta()
            ro = self.collect(steps)
            self._imitated = ro.imitation
            metrics = self.update(ro)
            fps = self.last_collected / (time.perf_counter() - t0)  # the job's env steps per second
            metrics.update(self.episode_metrics())
            metrics["train/fps"] = fps
            metrics["train/imitation"] = float(ro.imitation)
            metrics["train/lr"] = self.opt.param_groups[0]["lr"]
            if ro.imitation:
                metrics["train/expert_beta"] = beta  # the probability the expert acted in this rollout
            if self._stage is not None:
                metrics["train/max_start_distance"] = self._stage[1]
            if distributed.ranks_needed(self.cfg.ppo.sync_fraction) is not None:
                metrics["dist/collected_fraction"] = self.collected_fraction
            metrics = distributed.allreduce_metrics(metrics)  # mean over ranks (episode counts summed)
            fps = metrics["train/fps"]
            if on_update:
                on_update(UpdateStats(self.step, self.updates, steps, fps, metrics))

    # -- checkpoints ----------------------------------------------------------------------

    def state(self) -> dict:
        """What a checkpoint needs beyond the weights: counters and the sampling RNG (of every rank).

        With several ranks this gathers each rank's generator: call it on every rank alike.
        """
        mine = self.gen.get_state().tolist()
        extra: dict = {"step": self.step, "updates": self.updates, "generator": mine}
        if self.goal_head is not None:
            extra["goal_head"] = {
                k: v.detach().cpu().tolist() for k, v in self.goal_head.state_dict().items()
            }
        if distributed.world_size() > 1:
            extra.update(world_size=distributed.world_size(), generators=distributed.gather_objects(mine))
        return extra

    def load_state(self, extra: dict, optimizer_state: dict) -> None:
        self.step, self.updates = int(extra["step"]), int(extra["updates"])
        r, gens = distributed.rank(), extra.get("generators")
        if gens is not None and extra.get("world_size") == distributed.world_size():
            self.gen.set_state(torch.tensor(gens[r], dtype=torch.uint8))
        elif r == 0:
            self.gen.set_state(torch.tensor(extra["generator"], dtype=torch.uint8))
        # else: a world size the checkpoint did not have: this rank keeps its own seed's stream
        if (self.goal_head is not None) != ("goal_head" in extra):
            raise UserError(
                f"checkpoint at step {extra['step']}: its goal-in-view head does not match ppo.goal_aux_coef={self.cfg.ppo.goal_aux_coef}"
            )
        if self.goal_head is not None:
            self.goal_head.load_state_dict({k: torch.tensor(v) for k, v in extra["goal_head"].items()})
        self.opt.load_state_dict(optimizer_state)
