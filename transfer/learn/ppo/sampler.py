"""Vectorised samplers: N envs spread over W worker processes, stepped in lockstep.

On a 2-core machine one process per env (gymnasium's AsyncVectorEnv) would mean 16 processes
fighting over 2 cores; W workers that each step their share of envs in turn keep the renderers
busy with little context switching. Episodes auto-reset inside the workers; `workers=0` runs
every env in this process (deterministic and easy to debug).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from transfer.learn.teacher import AnyTeacher, make_teacher

EnvFactory = Callable[[], Any]  # returns a gymnasium env with obs {"rgb", "goal"}


@dataclass
class StepBatch:
    rgb: np.ndarray  # uint8 (N, H, W, 3): the observation to act on next (a new episode's first after a done)
    goal: np.ndarray  # int64 (N,)
    reward: np.ndarray  # float32 (N,)
    done: np.ndarray  # bool (N,): the episode ended at this step (terminated or truncated)
    success: np.ndarray  # bool (N,): for ended episodes, whether they succeeded
    length: np.ndarray  # int64 (N,): for ended episodes, their length
    # uint8 (N,): `_label`'s bits for the observation to act on next (0 for envs asked for none)
    label: np.ndarray


class SamplerError(RuntimeError):
    """A worker died or raised; the message carries its last line."""


STOP_BIT, VIEW_BIT = 1, 2  # the bits of a StepBatch label


def _label(env) -> int:
    """Privileged labels of the env's current state as bits, for the envs asked for them (set by
    `Sampler.configure`): STOP_BIT where Done would succeed (`label_stops`: a segmentation render only
    where a goal is within reach, else a distance test), VIEW_BIT where an instance of the goal shows
    at any distance (`label_views`: one segmentation render)."""
    bits = STOP_BIT if getattr(env, "label_stops", False) and env.would_succeed() else 0
    if getattr(env, "label_views", False) and env.goal_in_view():
        bits |= VIEW_BIT
    return bits


def _reset(env, seed: int | None) -> tuple[np.ndarray, int, int]:
    obs, _ = env.reset(seed=seed)
    return obs["rgb"], int(obs["goal"]), _label(env)


def _step_all(envs: list, actions: np.ndarray) -> tuple:
    rgb, goal, rew, done, succ, length, label = [], [], [], [], [], [], []
    for env, a in zip(envs, actions):
        obs, r, term, trunc, info = env.step(int(a))
        ended = term or trunc
        steps = env.episode.steps if hasattr(env, "episode") else info.get("steps", 0)
        if ended:
            obs_rgb, obs_goal, obs_label = _reset(env, None)
        else:
            obs_rgb, obs_goal, obs_label = obs["rgb"], int(obs["goal"]), _label(env)
        rgb.append(obs_rgb)
        goal.append(obs_goal)
        rew.append(r)
        done.append(ended)
        succ.append(bool(info.get("success", False)) and ended)
        length.append(steps if ended else 0)
        label.append(obs_label)
    return (
        np.stack(rgb),
        np.array(goal, np.int64),
        np.array(rew, np.float32),
        np.array(done),
        np.array(succ),
        np.array(length, np.int64),
        np.array(label, np.uint8),
    )


def _expert_all(envs: list, teachers: list[AnyTeacher]) -> np.ndarray:
    return np.array([t.action(env) for env, t in zip(envs, teachers)], np.int64)


def _configure(envs: list, attrs: dict) -> None:
    for env in envs:
        for name, value in attrs.items():
            if not hasattr(env, name):
                raise AttributeError(f"env has no option {name!r}")
            setattr(env, name, value)


def _worker(conn, factory: EnvFactory, seeds: list[int], teacher: str) -> None:
    # Ctrl-C reaches the whole process group: the trainer handles it (one line, the run marked
    # failed) and closes its samplers; a worker that raised KeyboardInterrupt too would print a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        envs = [factory() for _ in seeds]
        teachers = [make_teacher(teacher) for _ in envs]
        while True:
            try:
                cmd, arg = conn.recv()
            except EOFError:  # the parent died (a killed trainer or rank): nobody to answer
                return
            if cmd == "reset":
                pairs = [_reset(env, s) for env, s in zip(envs, seeds)]
                conn.send(
                    (
                        "ok",
                        (
                            np.stack([p[0] for p in pairs]),
                            np.array([p[1] for p in pairs], np.int64),
                            np.array([p[2] for p in pairs], np.uint8),
                        ),
                    )
                )
            elif cmd == "step":
                conn.send(("ok", _step_all(envs, arg)))
            elif cmd == "expert":
                conn.send(("ok", _expert_all(envs, teachers)))
            elif cmd == "configure":
                _configure(envs, arg)
                conn.send(("ok", None))
            elif cmd == "close":
                for env in envs:
                    env.close()
                conn.send(("ok", None))
                return
    except Exception as e:
        with contextlib.suppress(OSError):  # unless the parent is gone
            conn.send(
                ("error", f"{type(e).__name__}: {e} | {traceback.format_exc().splitlines()[-2].strip()}")
            )


@contextlib.contextmanager
def _allocator_decay_on():
    """Spawn workers without the learner's jemalloc setting `dirty_decay_ms:-1` (never purge).

    That setting speeds up the learner's large-tensor updates, but in a SAPIEN worker (lavapipe's
    allocations) it made memory grow without bound: 8 envs calling Done every step went from
    324 MB to 7.4 GB in 200 steps, and a demo adaptation's workers were OOM-killed at 12 GB each;
    with jemalloc's default decay the same loop stays at about 500 MB. Workers read MALLOC_CONF
    at start-up, so it is cleared for the spawn and restored after.
    """
    saved = os.environ.pop("MALLOC_CONF", None)
    try:
        yield
    finally:
        if saved is not None:
            os.environ["MALLOC_CONF"] = saved


class Sampler:
    """`num_envs` envs from `factory`, env k first reset with seed `seed * 10_000 + first_env + k`.

    A DD-PPO rank passes the index of its first env in the job (`first_env`), so ranks step
    different episodes and N ranks together reset the envs one process with all of them would.
    `teacher` names the imitation teacher of every env (`transfer.learn.teacher.TEACHERS`).
    """

    def __init__(
        self,
        factory: EnvFactory,
        num_envs: int,
        workers: int,
        seed: int,
        first_env: int = 0,
        teacher: str = "expert",
    ) -> None:
        make_teacher(teacher)  # an unknown name fails here, not in a worker
        if workers > num_envs:
            workers = num_envs
        self.num_envs = num_envs
        seeds = [seed * 10_000 + first_env + k for k in range(num_envs)]
        self._local = None
        self._pending: np.ndarray | None = None  # a local group's actions between step_async and step_wait
        self._in_flight: set[int] = set()  # groups whose step was sent and not yet received
        # the label bits (`_label`) of the last reset's observations
        self.reset_labels = np.zeros(num_envs, np.uint8)
        self._conns = []
        self._procs = []
        if workers == 0:
            self._local = [factory() for _ in seeds]
            self._teachers = [make_teacher(teacher) for _ in seeds]
            self._seeds = seeds
            return
        ctx = mp.get_context("spawn")  # torch in the parent: never fork it
        chunks = np.array_split(np.arange(num_envs), workers)
        self._bounds = [(int(c[0]), int(c[-1]) + 1) for c in chunks]  # each worker's slice of the actions
        with _allocator_decay_on():
            for chunk in chunks:
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=_worker, args=(child, factory, [seeds[i] for i in chunk], teacher), daemon=True
                )
                proc.start()
                self._conns.append(parent)
                self._procs.append(proc)

    def _receive(self, i: int):
        conn, proc = self._conns[i], self._procs[i]
        try:
            status, payload = conn.recv()
        except EOFError:
            raise SamplerError(f"sampler worker {proc.pid} died (exit code {proc.exitcode})") from None
        if status != "ok":
            raise SamplerError(f"sampler worker failed: {payload}")
        return payload

    def _ask(self, cmd: str, args: list) -> list:
        self._idle(range(len(self._conns)))
        for conn, arg in zip(self._conns, args):
            conn.send((cmd, arg))
        return [self._receive(i) for i in range(len(self._conns))]

    # -- groups: one per worker, stepped one at a time so that acting overlaps rendering --------

    @property
    def worker_pids(self) -> list[int]:
        """The worker processes' ids (none with workers=0): for CPU-time accounting in benchmarks."""
        return [int(p.pid) for p in self._procs if p.pid is not None]

    @property
    def groups(self) -> list[tuple[int, int]]:
        """The [lo, hi) env slices that `step_async` / `step_wait` / `expert_actions` take as a group."""
        return [(0, self.num_envs)] if self._local is not None else list(self._bounds)

    def step_async(self, group: int, actions: np.ndarray) -> None:
        """Start stepping one group's envs; `step_wait(group)` returns the batch.

        A trainer acts for the next group while this one renders: on 2 cores the policy's
        forward pass and the renderers then share the CPU instead of taking turns.
        """
        if group in self._in_flight:
            raise RuntimeError(
                f"sampler group {group} already has a step in flight: step_wait({group}) first"
            )
        if self._local is not None:
            self._pending = actions  # stepped in step_wait: one process, nothing to overlap
        else:
            self._conns[group].send(("step", actions))
        self._in_flight.add(group)

    def step_wait(self, group: int) -> StepBatch:
        if group not in self._in_flight:
            raise RuntimeError(f"sampler group {group} has no step in flight")
        self._in_flight.discard(group)
        if self._local is not None:
            actions, self._pending = self._pending, None
            assert actions is not None  # step_async stored them
            return StepBatch(*_step_all(self._local, actions))
        return StepBatch(*self._receive(group))

    def _idle(self, groups: list[int] | range) -> None:
        """Refuse a command to a worker whose step reply is still unread (it would be read as this command's)."""
        busy = sorted(self._in_flight.intersection(groups))
        if busy:
            raise RuntimeError(f"sampler groups {busy} have steps in flight: step_wait them first")

    def reset(self) -> tuple[np.ndarray, np.ndarray]:
        """Every env's first observation and goal; their label bits (see `_label`) land in `reset_labels`."""
        if self._local is not None:
            pairs = [_reset(env, s) for env, s in zip(self._local, self._seeds)]
            self.reset_labels = np.array([p[2] for p in pairs], np.uint8)
            return np.stack([p[0] for p in pairs]), np.array([p[1] for p in pairs], np.int64)
        parts = self._ask("reset", [None] * len(self._conns))
        self.reset_labels = np.concatenate([p[2] for p in parts])
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    def step(self, actions: np.ndarray) -> StepBatch:
        """Step every env at once: each group started, then each waited for."""
        groups = range(len(self.groups))
        self._idle(groups)
        for g, (lo, hi) in zip(groups, self.groups):
            self.step_async(g, actions[lo:hi])
        parts = [self.step_wait(g) for g in groups]
        return (
            parts[0]
            if len(parts) == 1
            else StepBatch(
                *(np.concatenate([getattr(p, f) for p in parts]) for f in StepBatch.__dataclass_fields__)
            )
        )

    def expert_actions(self, group: int | None = None) -> np.ndarray:
        """The expert's next action in each env, or in one group's (privileged: for the imitation warm-up only)."""
        if self._local is not None:
            return _expert_all(self._local, self._teachers)
        if group is not None:
            self._idle([group])
            self._conns[group].send(("expert", None))
            return self._receive(group)
        return np.concatenate(self._ask("expert", [None] * len(self._conns)))

    def configure(self, **attrs: object) -> None:
        """Set env options (a curriculum's start distances) on every env; they apply from the next reset."""
        if self._local is not None:
            _configure(self._local, attrs)
            return
        self._ask("configure", [attrs] * len(self._conns))

    def close(self) -> None:
        if self._local is not None:
            for env in self._local:
                env.close()
            self._local, self._pending = None, None
            self._in_flight.clear()
            return
        for i, conn in enumerate(self._conns):
            try:
                if i in self._in_flight:  # a step sent before an error: its reply is not the close's
                    conn.recv()
                conn.send(("close", None))
                conn.recv()
            except (OSError, EOFError):
                pass
        self._in_flight.clear()
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
        self._conns, self._procs = [], []
