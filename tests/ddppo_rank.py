"""One rank of tests/test_distributed.py's 2-process job (started by torchrun): writes what the tests compare.

equiv    -- Trainer.update on this rank's half of a fixed rollout (OUT/equiv.pt): parameters after it
sync     -- 4 PPO iterations on the cue task, 2 of the 4 envs here: parameter digest per update
preempt  -- the same with the straggler rule (sync_fraction 0.5) and this rank slow when it is rank 1
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch

from transfer.config import load_config
from transfer.learn.policy import build_policy
from transfer.learn.ppo import distributed
from transfer.learn.ppo.cue_env import CueMemoryEnv, make_cue_env
from transfer.learn.ppo.rollout import Rollout
from transfer.learn.ppo.sampler import Sampler
from transfer.learn.ppo.trainer import Trainer


class SlowCueEnv(CueMemoryEnv):
    def step(self, action: int) -> tuple:
        time.sleep(0.02)
        return super().step(action)


def trainer_for(cfg, envs: int, factory=make_cue_env) -> Trainer:
    n = envs // distributed.world_size()
    policy = build_policy(cfg)
    trainer = Trainer(cfg, policy, Sampler(factory, n, 0, cfg.run.seed, first_env=distributed.rank() * n))
    distributed.broadcast_parameters(policy)
    return trainer


def equiv(out: Path) -> None:
    spec = torch.load(out / "equiv.pt", weights_only=True)
    cfg = load_config("smoke", overrides=spec["overrides"])
    n = spec["rollout"]["goal"].shape[1]
    trainer = trainer_for(cfg, n)
    half = n // distributed.world_size()
    envs = slice(distributed.rank() * half, (distributed.rank() + 1) * half)
    part = {k: (v[envs] if k == "hidden0" else v[:, envs]) for k, v in spec["rollout"].items()}
    trainer.update(Rollout(**part))
    torch.save(trainer.policy.state_dict(), out / f"equiv-rank{distributed.rank()}.pt")


def iterate(out: Path, name: str, overrides: list[str], factory) -> None:
    cfg = load_config("smoke", overrides=["ppo.workers=0", *overrides])
    trainer = trainer_for(cfg, cfg.ppo.num_envs, factory)
    trainer.policy.train()
    lines = []
    for _ in range(4):
        ro = trainer.collect(16)
        trainer.update(ro)
        lines.append(
            {
                "params": distributed.parameter_digest(trainer.policy),
                "data": float(ro.rewards.sum() + ro.actions.float().mean()),
                "collected": ro.steps,
                "step": trainer.step,
            }
        )
    (out / f"{name}-rank{distributed.rank()}.json").write_text(json.dumps(lines))


def main() -> None:
    out = Path(sys.argv[1])
    distributed.setup(60.0)
    equiv(out)
    iterate(out, "sync", [], make_cue_env)
    slow = SlowCueEnv if distributed.rank() == 1 else CueMemoryEnv
    iterate(out, "preempt", ["ppo.sync_fraction=0.5"], slow)
    distributed.shutdown()


if __name__ == "__main__":
    main()
