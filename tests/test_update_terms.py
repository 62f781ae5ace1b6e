"""`Trainer.update` on fixed batches: the losses, the metrics and the updated weights of every phase.

The expected values in `tests/data/update_golden.json` were written by the update as it stood
before its losses became composed terms (commit d1a6f9a), so this test holds the rewrite to the
same numbers. On the platform that wrote them (its torch version and CPU capability are in the
file) they must match to the last bit; elsewhere a BLAS kernel may round differently, so there
they must match to 1e-5. Rewrite the file only for a change meant to move the numbers:

    UPDATE_GOLDEN=1 python -m pytest tests/test_update_terms.py

One metric change was meant: the old update computed the stop term in a critic warm-up, logged
it, then replaced the loss by the value loss alone; the composed one does not compute a term it
does not sum, so those two metrics (`NO_LONGER_LOGGED`) are gone there. Losses and weights are not.

The two `rl_value_clip` cases were added when the clipped value loss came (ppo.value_clip): the
cases before them train with the plain value error they were recorded with, and the file's other
entries were left as they were (a rewrite would drop the two metrics above).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from pathlib import Path

import pytest
import torch

from domains.registry import make_env
from domains.spec import GOAL_CATEGORIES
from transfer.config import load_config
from transfer.learn.policy import build_policy
from transfer.learn.ppo.rollout import Rollout
from transfer.learn.ppo.sampler import Sampler
from transfer.learn.ppo.trainer import Trainer

GOLDEN = Path(__file__).parent / "data" / "update_golden.json"
NO_LONGER_LOGGED = {"critic_warmup": {"losses/stop_aux", "train/stop_label_rate"}}
T, N = 12, 4

# Each case: config overrides, whether the rollout is an imitation one, the trainer's step when it
# began (which puts it in a critic warm-up or not), and how many of its T rows were collected.
CASES: dict[str, tuple[tuple[str, ...], bool, int, int]] = {
    "imitation": (("ppo.imitation_steps=1000", "ppo.goal_aux_coef=1.0", "ppo.stop_aux_coef=0.5"), True, 0, T),
    "critic_warmup": (
        (
            "ppo.imitation_steps=1000",
            "ppo.critic_warmup_steps=1000",
            "ppo.kickstart_coef=1.0",
            "ppo.goal_aux_coef=1.0",
            "ppo.stop_aux_coef=0.5",
        ),
        False,
        1500,
        T,
    ),
    "rl_all_terms": (
        (
            "ppo.imitation_steps=1000",
            "ppo.kickstart_coef=1.0",
            "ppo.goal_aux_coef=1.0",
            "ppo.stop_aux_coef=0.5",
        ),
        False,
        5000,
        T,
    ),
    "rl_paper": ((), False, 5000, T),
    "rl_padded": (("ppo.stop_aux_coef=0.5",), False, 5000, 7),
    # Recorded when the clipped value loss came (ppo.value_clip, now the default); the cases above
    # keep the plain value error they were recorded with (run_case's base overrides).
    "rl_value_clip": (("ppo.value_clip=true",), False, 5000, T),
    "rl_value_clip_padded": (("ppo.value_clip=true", "ppo.stop_aux_coef=0.5"), False, 5000, 7),
}


def fixed_rollout(trainer: Trainer, imitation: bool, collected: int) -> Rollout:
    """A (T, N) rollout drawn from one seeded generator: features, actions, labels, rewards, episode ends."""
    g = torch.Generator().manual_seed(7)
    c = trainer.policy.backbone.out_channels
    ro = Rollout.empty(T, N, (c, 7, 7), torch.float32, trainer.cfg.model.hidden)
    ro.obs.copy_(torch.rand(T, N, c, 7, 7, generator=g))
    ro.goal.copy_(torch.randint(len(GOAL_CATEGORIES), (T, N), generator=g))
    ro.actions.copy_(torch.randint(6, (T, N), generator=g))
    ro.prev_action.copy_(torch.randint(7, (T, N), generator=g))
    ro.dones.copy_((torch.rand(T, N, generator=g) < 0.15).float())
    ro.masks[1:] = 1.0 - ro.dones[:-1]
    ro.logp.copy_(-torch.rand(T, N, generator=g) * 2 - 0.5)
    ro.values.copy_(torch.randn(T + 1, N, generator=g) * 0.3)
    ro.rewards.copy_(torch.randn(T, N, generator=g) * 0.1)
    ro.hidden0.copy_(torch.randn(N, trainer.cfg.model.hidden, generator=g) * 0.1)
    ro.expert.copy_(torch.randint(6, (T, N), generator=g))
    ro.labels.copy_((torch.rand(T, N, generator=g) < 0.3).float())
    ro.views.copy_((torch.rand(T, N, generator=g) < 0.4).float())
    ro.imitation, ro.collected = imitation, collected
    if collected < T:  # what the straggler rule leaves: zero rows past the cut
        for name in (
            "obs",
            "goal",
            "prev_action",
            "masks",
            "actions",
            "logp",
            "rewards",
            "dones",
            "expert",
            "labels",
            "views",
        ):
            getattr(ro, name)[collected:] = 0
        ro.values[collected + 1 :] = 0
    return ro


def run_case(overrides: tuple[str, ...], imitation: bool, began: int, collected: int) -> dict:
    cfg = load_config(
        "smoke",
        overrides=[
            "ppo.workers=0",
            f"ppo.num_envs={N}",
            "ppo.epochs=2",
            "ppo.minibatches=2",
            "model.bottleneck=codebook",
            "ppo.value_clip=false",
            *overrides,
        ],
    )
    torch.manual_seed(0)
    sampler = Sampler(functools.partial(make_env, "pybullet-houses", "train", resolution=32), N, 0, seed=0)
    try:
        trainer = Trainer(cfg, build_policy(cfg), sampler)
        start = {name: prm.detach().clone() for name, prm in trainer.policy.named_parameters()}
        ro = fixed_rollout(trainer, imitation, collected)
        trainer.step, trainer.last_collected = began + T * N, T * N
        torch.manual_seed(1)  # the codebook's dropout draws from the global stream
        metrics = trainer.update(ro)
    finally:
        sampler.close()
    weights = hashlib.sha256()
    for prm in trainer.params:
        weights.update(prm.detach().contiguous().numpy().tobytes())
    sums = {name: float(prm.detach().double().sum()) for name, prm in trainer.policy.named_parameters()}
    moved = sorted(
        name for name, prm in trainer.policy.named_parameters() if not torch.equal(prm.detach(), start[name])
    )
    return {"metrics": metrics, "weights_sha256": weights.hexdigest(), "parameter_sums": sums, "moved": moved}


def platform() -> dict[str, str]:
    return {
        "torch": torch.__version__,
        "cpu": torch.backends.cpu.get_cpu_capability(),
        "threads": str(torch.get_num_threads()),
    }


@pytest.fixture(scope="module")
def golden(one_thread: None) -> dict:
    if os.environ.get("UPDATE_GOLDEN") == "1":
        GOLDEN.parent.mkdir(exist_ok=True)
        GOLDEN.write_text(
            json.dumps(
                {"platform": platform(), "cases": {k: run_case(*v) for k, v in CASES.items()}},
                indent=1,
                sort_keys=True,
            )
            + "\n"
        )
    return json.loads(GOLDEN.read_text())


@pytest.mark.parametrize("case", sorted(CASES))
def test_the_update_gives_the_recorded_losses_and_weights(case: str, golden: dict, one_thread: None) -> None:
    got, want = run_case(*CASES[case]), dict(golden["cases"][case])
    want["metrics"] = {k: v for k, v in want["metrics"].items() if k not in NO_LONGER_LOGGED.get(case, set())}
    assert sorted(got["metrics"]) == sorted(want["metrics"]) and got["moved"] == want["moved"], case
    if golden["platform"] == platform():
        assert got["metrics"] == want["metrics"]
        assert got["weights_sha256"] == want["weights_sha256"]
    else:
        assert got["metrics"] == pytest.approx(want["metrics"], rel=1e-5, abs=1e-7)
        assert got["parameter_sums"] == pytest.approx(want["parameter_sums"], rel=1e-5, abs=1e-6)


def test_the_cases_reach_every_phase_and_term(golden: dict) -> None:
    """The cases are not vacuous: each phase shows in its metrics, and the critic warm-up moves only the critic."""
    cases = golden["cases"]
    assert (
        "losses/imitation" in cases["imitation"]["metrics"]
        and "losses/kickstart" not in cases["imitation"]["metrics"]
    )
    assert cases["critic_warmup"]["metrics"]["train/critic_only"] == 1.0
    assert {"losses/kickstart", "losses/goal_aux", "losses/stop_aux"} <= set(cases["rl_all_terms"]["metrics"])
    assert not {"losses/kickstart", "losses/goal_aux", "losses/stop_aux", "losses/imitation"} & set(
        cases["rl_paper"]["metrics"]
    )
    moved = cases["critic_warmup"]["moved"]
    assert moved and all(k.startswith("critic.") for k in moved), moved
    assert any(k.startswith("actor.") for k in cases["rl_paper"]["moved"])
