"""Typed requests: what a command asks for, built once by the CLI and passed whole through
`transfer.api` and `transfer.jobs.launch` to the job that runs it. Torch-free, so the CLI builds them
without importing a learner."""

from __future__ import annotations

import hashlib
import json
import shlex
from dataclasses import asdict, dataclass

from transfer.errors import UserError

# The policy's parameter groups, which a freeze plan names (transfer.learn.policy partitions its parameters into them).
# "scorer" is the codebook's scoring layer: the paper's text keeps the codebook frozen while adapting,
# its figure caption lists "the codebook scoring function" among the finetuned parts; a group of its
# own lets a freeze plan follow either (`--freeze policy,codebook` trains it: the caption's reading;
# `--freeze policy,codebook,scorer` keeps it: the text's). EmbCLIP has no scorer (an empty group).
GROUPS: tuple[str, ...] = ("backbone", "adaptation", "scorer", "codebook", "policy")


def stored_groups(
    frozen: tuple[str, ...] | list[str], trainable: tuple[str, ...] | list[str]
) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """An adaptation's stored (frozen, trainable) groups in today's GROUPS. A run adapted before the
    scorer had a group of its own lists it in neither; its scorer was part of the adaptation group
    then, so it goes with that group here, and the run reads (and resumes) as it trained."""
    frozen, trainable = tuple(frozen), tuple(trainable)
    if "scorer" in frozen or "scorer" in trainable:
        return frozen, trainable
    if "adaptation" in frozen:
        frozen = (*frozen, "scorer")
    else:
        trainable = (*trainable, "scorer")
    order = {g: i for i, g in enumerate(GROUPS)}
    return tuple(sorted(frozen, key=order.get)), tuple(sorted(trainable, key=order.get))  # type: ignore[arg-type]


BACKENDS: tuple[str, ...] = ("local", "ray")


@dataclass(frozen=True)
class Backend:
    """Where a sweep's trials run (`transfer sweep --backend`). `local`: processes on this machine,
    claiming trials from the registry file (`--jobs`). `ray`: tasks on a Ray cluster (`--address`
    its head, none: a Ray instance started here), each declaring `cpus_per_trial` CPUs and retried
    up to `max_retries` times when its worker dies; this process alone writes the registry."""

    name: str = "local"
    address: str | None = None
    cpus_per_trial: int = 1
    max_retries: int = 3

    def __post_init__(self) -> None:
        if self.name not in BACKENDS:
            raise UserError(f"--backend {self.name!r}: unknown; allowed: {', '.join(BACKENDS)}")
        if self.address is not None and self.name != "ray":
            raise UserError(f"--address {self.address}: a Ray cluster's; allowed: with --backend ray")
        if self.cpus_per_trial < 1:
            raise UserError(f"--cpus-per-trial {self.cpus_per_trial}: allowed: 1 or more")
        if self.cpus_per_trial != 1 and self.name != "ray":
            raise UserError(
                f"--cpus-per-trial {self.cpus_per_trial}: a Ray task's; allowed: with --backend ray (locally, --jobs shares the cores)"
            )
        if self.max_retries < 0:
            raise UserError(f"Backend.max_retries {self.max_retries}: allowed: 0 or more")


@dataclass(frozen=True)
class AdaptRequest:
    """`transfer adapt`: a pretrained agent carried into `domain`, finetuning what `freeze` leaves trainable."""

    source: str  # a finished pretrain run: RUN, RUN:STEP or pretrained:NAME
    domain: str = "sapien-scenes"
    freeze: str = "policy,codebook"  # "none" or a comma list of parameter groups
    unfreeze: tuple[str, ...] = ()  # groups frozen by default that train anyway (backbone)
    lr: float | None = None  # Adam's lr; None: the source run's ppo.lr
    preset: str | None = None  # the scale (ppo and run keys) of a preset
    overrides: tuple[str, ...] = ()  # `key=value` config overrides, applied last
    seed: int | None = None  # None: the source run's seed
    allow_oracle: bool = False  # accept a source pretrained on privileged perception


@dataclass(frozen=True)
class SweepSpec:
    source: str  # RUN or RUN:STEP (or pretrained:NAME until run_sweep resolves it)
    domain: str
    freeze: str
    lrs: tuple[float, ...]
    seeds: tuple[int, ...]
    unfreeze: tuple[str, ...] = ()
    preset: str | None = None
    overrides: tuple[str, ...] = ()
    val_episodes: int = 20
    test_episodes: int = 50
    # a source trained on privileged perception (a diagnostic) is refused unless set
    allow_oracle: bool = False
    # The seeds the lr is chosen on; the other seeds run at the chosen lr only. Empty: every
    # (lr, seed) of the grid runs and the lr is chosen on all of them.
    lr_seeds: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.val_episodes < 1 or self.test_episodes < 1:
            raise UserError(
                f"--val-episodes and --test-episodes must be at least 1, got {self.val_episodes} and {self.test_episodes}"
            )
        stray = sorted(set(self.lr_seeds) - set(self.seeds))
        if stray:
            raise UserError(
                f"--lr-seeds {','.join(map(str, stray))} not in --seeds {','.join(map(str, self.seeds))}; allowed: a subset of --seeds"
            )
        if set(self.lr_seeds) == set(
            self.seeds
        ):  # every seed chooses: the plain grid, and its key, so its sweep resumes
            object.__setattr__(self, "lr_seeds", ())

    def adapt_request(
        self, lr: float, seed: int | None = None, overrides: tuple[str, ...] | None = None
    ) -> AdaptRequest:
        """The adaptation one trial runs: this sweep's source, domain and freezing at (lr, seed)."""
        return AdaptRequest(
            self.source,
            self.domain,
            self.freeze,
            self.unfreeze,
            lr,
            self.preset,
            self.overrides if overrides is None else overrides,
            seed,
            self.allow_oracle,
        )

    def choice_seeds(self) -> tuple[int, ...]:
        return self.lr_seeds or self.seeds

    def later_seeds(self) -> tuple[int, ...]:
        """The seeds run only at the chosen lr."""
        return tuple(s for s in self.seeds if s not in self.choice_seeds())

    def trial_count(self) -> int:
        return len(self.lrs) * len(self.choice_seeds()) + len(self.later_seeds())

    def command(self) -> str:
        """The `transfer sweep` command that opens (or resumes) this sweep, as a shell line."""
        parts = ["transfer", "sweep", "--from", self.source, "--domain", self.domain, "--freeze", self.freeze]
        parts += [a for g in self.unfreeze for a in ("--unfreeze", g)]
        parts += ["--lrs", ",".join(f"{lr:g}" for lr in self.lrs), "--seeds", ",".join(map(str, self.seeds))]
        if self.lr_seeds:
            parts += ["--lr-seeds", ",".join(map(str, self.lr_seeds))]
        if self.preset:
            parts += ["--preset", self.preset]
        parts += [a for kv in self.overrides for a in ("--set", kv)]
        parts += ["--val-episodes", str(self.val_episodes), "--test-episodes", str(self.test_episodes)]
        if self.allow_oracle:
            parts.append("--allow-oracle")
        return shlex.join(parts)

    def key(self) -> str:
        fields = asdict(self)
        # Left out at their defaults, so sweeps opened before these fields existed keep their keys (and resume).
        if not self.allow_oracle:
            del fields["allow_oracle"]
        if not self.lr_seeds:
            del fields["lr_seeds"]
        else:
            fields["lr_seeds"] = sorted(self.lr_seeds)
        # Since an adaptation trains at its own PPO schedule (transfer.config.presets.ADAPT_SCHEDULES), not
        # its source's pretraining stages, the same settings train otherwise than a sweep opened before:
        # the key says so, so that such a sweep is never resumed with trials of both schedules (the same
        # command opens a new sweep instead). Likewise since its value loss is clipped (ppo.value_clip).
        fields["schedule"] = "adaptation's own, clipped value loss"
        blob = json.dumps({**fields, "lrs": sorted(self.lrs), "seeds": sorted(self.seeds)}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()


def parse_floats(text: str, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise UserError(f"{what} {text!r} is not a comma list of numbers (e.g. 1e-4,3e-4)") from None
    if not values or any(not 0 < v < 1 for v in values):
        raise UserError(f"{what} {text!r}: each learning rate must be in (0, 1)")
    return values


def parse_ints(text: str, what: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise UserError(f"{what} {text!r} is not a comma list of integers (e.g. 0,1,2)") from None
    if not values or any(v < 0 for v in values) or len(set(values)) != len(values):
        raise UserError(f"{what} {text!r}: seeds must be distinct integers >= 0")
    return values
