"""Runs a script of benchmarks/ or probes/ in its --smoke mode and returns the JSON it printed:
tests/test_benchmarks.py and tests/test_probes.py share it.

The scripts run inside the test process, as `python SCRIPT` would run them (`runpy`, run_name
`__main__`, the script's folder first on sys.path): a subprocess each cost its own torch import,
and every sampler worker it spawned imported the script's torch again as `__mp_main__` (about
4.5 s a process, measured). `make bench`'s env_throughput.py and the torchrun one still run as
subprocesses, so a script's own entry point stays checked too."""

from __future__ import annotations

import contextlib
import io
import json
import os
import runpy
import subprocess
import sys
from pathlib import Path

import torch


def run_script(path: Path, *args: str, cwd: Path, in_subprocess: bool = False) -> dict:
    """`python PATH --smoke ARGS` in `cwd`: the last JSON object it printed."""
    if in_subprocess:
        proc = subprocess.run(
            [sys.executable, str(path), "--smoke", *args],
            cwd=cwd,
            capture_output=True,
            text=True,
            check=False,
            timeout=600,
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        text = proc.stdout.strip()
    else:
        out, argv, path0, threads, here = (
            io.StringIO(),
            sys.argv,
            list(sys.path),
            torch.get_num_threads(),
            Path.cwd(),
        )
        sys.argv, sys.path[:0] = [str(path), "--smoke", *args], [str(path.parent)]
        try:
            os.chdir(cwd)
            with contextlib.redirect_stdout(out):
                runpy.run_path(str(path), run_name="__main__")
        except SystemExit as e:
            assert e.code in (None, 0), f"{path.name} exited {e.code}: {out.getvalue()[-3000:]}"
        finally:
            sys.argv, sys.path[:] = argv, path0
            os.chdir(here)
            torch.set_num_threads(threads)
        text = out.getvalue().strip()
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        # a script that prints progress lines first ends with its JSON
        return json.loads(text.splitlines()[-1])
