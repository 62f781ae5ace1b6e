"""The PPO loop (recurrent, with GAE): collect a (T, N) rollout, then a few epochs of updates.

Reads top to bottom like CleanRL's: one object holds the optimiser, the sampler and the agent's
running state (GRU state, previous action, episode-start masks); `run` alternates `collect` and
`update` and reports each update through a callback, so files and terminals stay outside.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from transfer.config import Config
from transfer.ppo.gae import compute_gae
from transfer.ppo.loss import ppo_loss
from transfer.ppo.rollout import Rollout
from transfer.ppo.sampler import Sampler


@dataclass
class UpdateStats:
    step: int  # env steps so far
    update: int
    rollout_length: int
    fps: float
    metrics: dict[str, float] = field(default_factory=dict)


def rollout_length(stages: tuple[tuple[int, int], ...], step: int) -> int:
    """The staged rollout length (the paper's 32 -> 64 -> 128 warm-up) at env step `step`."""
    done = 0
    for length, steps in stages:
        if steps == 0 or step < done + steps:
            return length
        done += steps
    return stages[-1][0]


def curriculum_stage(stages: tuple[tuple[float, float, int], ...], step: int) -> tuple[float, float] | None:
    """The (min, max) start distance of a curriculum at env step `step`; None without one."""
    done = 0
    for lo, hi, steps in stages:
        if steps == 0 or step < done + steps:
            return lo, hi
        done += steps
    return (stages[-1][0], stages[-1][1]) if stages else None


class Trainer:
    def __init__(self, cfg: Config, policy: nn.Module, sampler: Sampler, n_actions: int = 6) -> None:
        self.cfg, self.policy, self.sampler, self.n_actions = cfg, policy, sampler, n_actions
        self.params = [p for p in policy.parameters() if p.requires_grad]
        self.opt = torch.optim.Adam(self.params, lr=cfg.ppo.lr, eps=1e-5)
        self.gen = torch.Generator().manual_seed(cfg.run.seed)
        self.cache_features = not policy.backbone.trainable or not any(p.requires_grad for p in policy.backbone.parameters())
        self.step = 0
        self.updates = 0
        n = sampler.num_envs
        self._stage: tuple[float, float] | None = None
        self._apply_curriculum()  # before the first reset, so the first episodes follow it too
        rgb, goal = sampler.reset()
        self._rgb, self._goal = torch.from_numpy(rgb), torch.from_numpy(goal)
        self._hidden = torch.zeros(n, cfg.model.hidden)
        self._prev = torch.full((n,), n_actions, dtype=torch.long)
        self._mask = torch.zeros(n)
        self._return = torch.zeros(n)
        self.recent: deque[tuple[float, float, float]] = deque(maxlen=100)  # success, return, length

    # -- acting -------------------------------------------------------------------------

    def _apply_curriculum(self) -> None:
        """Move the samplers to the curriculum's stage for the current step (from their next resets)."""
        stage = curriculum_stage(self.cfg.domain.curriculum, self.step)
        if stage is not None and stage != self._stage:
            self.sampler.configure(min_start_distance=stage[0], max_start_distance=stage[1])
            self._stage = stage

    @torch.no_grad()
    def collect(self, steps: int) -> Rollout:
        n = self.sampler.num_envs
        feats = self.policy.encode(self._rgb)
        obs_shape, obs_dtype = (tuple(feats.shape[1:]), torch.float32) if self.cache_features else (tuple(self._rgb.shape[1:]), torch.uint8)
        ro = Rollout.empty(steps, n, obs_shape, obs_dtype, self.cfg.model.hidden)
        ro.hidden0.copy_(self._hidden)
        for t in range(steps):
            ro.obs[t] = feats if self.cache_features else self._rgb
            ro.goal[t], ro.prev_action[t], ro.masks[t] = self._goal, self._prev, self._mask
            out = self.policy.act(feats, self._goal, self._prev, self._hidden, self._mask)
            logits = out.logits.reshape(n, -1)
            action = torch.multinomial(torch.softmax(logits, -1), 1, generator=self.gen).squeeze(1)
            ro.actions[t], ro.values[t] = action, out.value.reshape(n)
            ro.logp[t] = torch.log_softmax(logits, -1).gather(1, action[:, None]).squeeze(1)
            batch = self.sampler.step(action.numpy())
            done = torch.from_numpy(batch.done)
            ro.rewards[t], ro.dones[t] = torch.from_numpy(batch.reward), done.float()
            self._track(batch)
            self._hidden = out.hidden
            self._rgb, self._goal = torch.from_numpy(batch.rgb), torch.from_numpy(batch.goal)
            self._prev = torch.where(done, torch.full_like(action, self.n_actions), action)
            self._mask = 1.0 - done.float()
            feats = self.policy.encode(self._rgb)
        ro.values[steps] = self.policy.act(feats, self._goal, self._prev, self._hidden, self._mask).value.reshape(n)
        self.step += steps * n
        return ro

    def _track(self, batch) -> None:  # noqa: ANN001
        self._return += torch.from_numpy(batch.reward)
        for i in np.flatnonzero(batch.done):
            self.recent.append((float(batch.success[i]), float(self._return[i]), float(batch.length[i])))
            self._return[i] = 0.0

    # -- learning -----------------------------------------------------------------------

    def update(self, ro: Rollout) -> dict[str, float]:
        p = self.cfg.ppo
        adv, ret = compute_gae(ro.rewards, ro.values, ro.dones, p.gamma, p.gae_lambda)
        n = ro.goal.shape[1]
        sums: dict[str, float] = {}
        count = 0
        for _ in range(p.epochs):
            order = torch.randperm(n, generator=self.gen)
            for idx in torch.tensor_split(order, min(p.minibatches, n)):
                mb = ro.envs_slice(idx)
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=p.bf16):
                    feats = mb["obs"] if self.cache_features else self._encode_seq(mb["obs"])
                    out = self.policy(feats, mb["goal"], mb["prev_action"], mb["hidden0"], mb["masks"])
                logits = out.logits.float()
                logp_all = torch.log_softmax(logits, -1)
                new_logp = logp_all.gather(-1, mb["actions"][..., None]).squeeze(-1)
                entropy = -(logp_all.exp() * logp_all).sum(-1)
                terms = ppo_loss(new_logp, mb["logp"], adv[:, idx], out.value.float(), ret[:, idx], entropy, p.clip, p.value_coef, p.entropy_coef)
                self.opt.zero_grad(set_to_none=True)
                terms.total.backward()
                grad_norm = nn.utils.clip_grad_norm_(self.params, p.max_grad_norm)
                self.opt.step()
                for k, v in (("policy", terms.policy), ("value", terms.value), ("entropy", terms.entropy), ("approx_kl", terms.approx_kl),
                             ("clip_fraction", terms.clip_fraction), ("grad_norm", grad_norm)):
                    sums[f"losses/{k}"] = sums.get(f"losses/{k}", 0.0) + float(v.detach())
                if out.probs is not None:
                    usage = out.probs.detach().float().reshape(-1, out.probs.shape[-1]).mean(0)
                    perplexity = torch.exp(-(usage * torch.log(usage + 1e-12)).sum())
                    sums["codebook/perplexity"] = sums.get("codebook/perplexity", 0.0) + float(perplexity)
                count += 1
        self.updates += 1
        return {k: v / count for k, v in sums.items()}

    def _encode_seq(self, frames: torch.Tensor) -> torch.Tensor:
        t, b = frames.shape[:2]
        return self.policy.encode(frames.reshape(t * b, *frames.shape[2:])).reshape(t, b, -1, 7, 7)

    # -- the loop -------------------------------------------------------------------------

    def episode_metrics(self) -> dict[str, float]:
        if not self.recent:
            return {}
        s, r, length = (float(np.mean(v)) for v in zip(*self.recent))
        return {"train/success_rate": s, "train/episode_return": r, "train/episode_length": length, "train/episodes": float(len(self.recent))}

    def run(self, total_steps: int, on_update: Callable[[UpdateStats], None] | None = None) -> None:
        self.policy.train()
        while self.step < total_steps:
            t0 = time.perf_counter()
            steps = rollout_length(self.cfg.ppo.rollout_stages, self.step)
            self._apply_curriculum()
            ro = self.collect(steps)
            metrics = self.update(ro)
            fps = steps * self.sampler.num_envs / (time.perf_counter() - t0)
            metrics.update(self.episode_metrics())
            metrics["train/fps"] = fps
            if self._stage is not None:
                metrics["train/max_start_distance"] = self._stage[1]
            if on_update:
                on_update(UpdateStats(self.step, self.updates, steps, fps, metrics))

    # -- checkpoints ----------------------------------------------------------------------

    def state(self) -> dict:
        """What a checkpoint needs beyond the weights: counters and the sampling RNG."""
        return {"step": self.step, "updates": self.updates, "generator": self.gen.get_state().tolist()}

    def load_state(self, extra: dict, optimizer_state: dict) -> None:
        self.step, self.updates = int(extra["step"]), int(extra["updates"])
        self.gen.set_state(torch.tensor(extra["generator"], dtype=torch.uint8))
        self.opt.load_state_dict(optimizer_state)
