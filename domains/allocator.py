"""Give freed memory back in a process started with jemalloc's never-purge setting.

`make` runs training with jemalloc and `MALLOC_CONF=dirty_decay_ms:-1,muzzy_decay_ms:-1`, which
speeds up the learner's large-tensor updates. In a process that renders with SAPIEN (lavapipe's
allocations) the same setting makes memory grow without bound: a 20-episode SAPIEN evaluation
went from 0.5 to 7.3 GB (about 350 MB an episode), and the demo's 50-episode test evaluation
filled the machine's 24 GB; with jemalloc's default decay it stays at 0.57 GB. Sampler workers
are spawned without the setting (transfer.learn.ppo.sampler); a SAPIEN env opened in the process
itself (evaluation, render) turns decay back on here, at run time, through jemalloc's mallctl.
"""

from __future__ import annotations

import ctypes
import functools
from typing import Any

# jemalloc 5.3's own defaults (Debian 12's): dirty pages purged over about 10 s, muzzy ones at once.
DECAY_MS = {"dirty": 10_000, "muzzy": 0}


def _mallctl() -> ctypes._CFuncPtr | None:  # type: ignore[name-defined]
    fn = getattr(ctypes.CDLL(None), "mallctl", None)  # present only where jemalloc is loaded
    if fn is not None:
        fn.argtypes = [
            ctypes.c_char_p,
            ctypes.c_void_p,
            ctypes.POINTER(ctypes.c_size_t),
            ctypes.c_void_p,
            ctypes.c_size_t,
        ]
        fn.restype = ctypes.c_int
    return fn


def _read(fn: Any, name: str, ctype: type) -> int:
    value, size = ctype(), ctypes.c_size_t(ctypes.sizeof(ctype))
    if fn(name.encode(), ctypes.byref(value), ctypes.byref(size), None, 0) != 0:
        raise OSError(f"mallctl {name} cannot be read")
    return int(value.value)


def _write(fn: Any, name: str, value: int) -> bool:
    v = ctypes.c_ssize_t(value)
    return fn(name.encode(), None, None, ctypes.byref(v), ctypes.sizeof(v)) == 0


@functools.cache
def decay_on() -> bool:
    """Where this process runs jemalloc with a decay off (-1), set it back to jemalloc's default
    in every arena (and new ones); True when it changed something. Once a process.

    It stays on for the rest of the process: a sweep whose trials run one after another in one
    process (`--jobs 1`) trains its later trials without never-purge once the first trial's
    evaluation opened SAPIEN, trading the learner's update speed-up for bounded memory."""
    fn = _mallctl()
    if fn is None:
        return False
    try:
        changed = False
        for kind, ms in DECAY_MS.items():
            if _read(fn, f"opt.{kind}_decay_ms", ctypes.c_ssize_t) >= 0:
                continue  # this kind decays already
            changed |= _write(fn, f"arenas.{kind}_decay_ms", ms)  # arenas made from now on
            for i in range(_read(fn, "arenas.narenas", ctypes.c_uint)):
                # fails for an arena not in use: nothing to do
                changed |= _write(fn, f"arena.{i}.{kind}_decay_ms", ms)
        return changed
    except OSError:
        return False
