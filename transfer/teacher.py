"""The DAgger teacher: the privileged expert's next action for one env, as the sampler's workers
ask for it during an imitation warm-up (`ppo.imitation_steps`)."""

from __future__ import annotations

from domains.expert import NoPlan


class Teacher:
    """The expert's next action for one env, from a plan made once and followed while it holds.

    Plans come from `env.teacher_plan()`: A* guided by a cost-to-go table built once per house
    and goal (~0.2 s), about 0.6 ms a plan (median; the unguided A* takes 40-60 ms from a start,
    150-230 ms on average). A plan is kept while the env did what it said and remade when the
    episode changed, an action other than the offered one was taken, or a move failed. A
    continued plan and a fresh one from the same state may break ties differently, so a run
    resumed mid-warm-up (its teachers start empty) gets equally short but not always identical labels.
    """

    def __init__(self) -> None:
        self._queue: list[str] = []
        self._offered: tuple[int, int, int] | None = None  # (episode id, steps, invalid) when queue[0] was offered

    def action(self, env) -> int:
        ep = env.episode
        if self._offered is not None and self._queue:
            eid, steps, invalid = self._offered
            if eid == id(ep) and ep.steps == steps + 1 and ep.invalid == invalid and ep.actions[-1] == env.actions.index(self._queue[0]):
                self._queue.pop(0)  # the offered action was taken and moved as planned
            else:
                self._queue = []
        if not self._queue:
            try:
                self._queue = list(env.teacher_plan().actions) or ["Done"]
            except NoPlan:  # no view of the goal is reachable from here: nothing left to find
                self._queue = ["Done"]
        self._offered = (id(ep), ep.steps, ep.invalid)
        return env.actions.index(self._queue[0])
