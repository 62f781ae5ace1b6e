"""One sweep trial carried between registries as bytes: what a cluster backend sends a worker (the
sweep's source, no trial) and what comes back (the one trial it ran, its runs and checkpoint).

Both are sweep packs (transfer.runs.sweep_packs) written from a subset of a sweep's trials, turned
into the bytes of an uncompressed tar so they travel in Ray's object store and not through any
shared file system. The head merges a trial that came back into its own registry in one write
transaction: the adapt run, its evaluations, metrics and checkpoint, and the trial row set
finished, all or nothing. Its trial row must still be the head's claim (`running` under the
head's pid), so a trial finished once is never finished twice.

Torch-free, like the registry.
"""

from __future__ import annotations

import io
import os
import shutil
import tarfile
from pathlib import Path

from transfer.errors import UserError
from transfer.runs.folders import read_verified
from transfer.runs.store import RunStore
from transfer.runs.sweep_packs import TRIALS, present_runs, read_sweep_pack, write_rows


def folder_bytes(folder: Path) -> bytes:
    """`folder`'s files as the bytes of an uncompressed tar (checkpoints compress poorly)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        tar.add(folder, arcname=".")
    return buf.getvalue()


def bytes_folder(blob: bytes, out: Path) -> Path:
    """The tar `blob` unpacked as the new folder `out` (plain files and folders only)."""
    out.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(blob), mode="r") as tar:
        tar.extractall(out, filter="data")  # no absolute paths, links out or devices
    return out


def merge_trial(store: RunStore, sweep: str, lr: float, seed: int, folder: Path) -> str:
    """Import trial (lr, seed) of `sweep` from the trial pack `folder` into `store`, whose row for
    it this process holds (`running`, its pid); returns the trial's adapt run. UserError, with
    nothing written, if the pack is of another sweep or trial, or the row is no longer ours."""
    doc = read_sweep_pack(folder)
    key = store.db.execute("SELECT key FROM sweeps WHERE id = ?", [sweep]).fetchone()
    if key is None or doc["sweep"]["key"] != key[0]:
        raise UserError(f"{folder}: a trial of another sweep than {sweep}; allowed: a trial pack of {sweep}")
    got = [t for t in doc["trials"] if t["status"] == "finished"]
    if len(doc["trials"]) != 1 or len(got) != 1 or (got[0]["lr"], got[0]["seed"]) != (lr, seed):
        raise UserError(
            f"{folder}: does not carry trial lr {lr:g} seed {seed} finished, and nothing else; allowed: that trial's pack"
        )
    trial = got[0]
    present = present_runs(store, doc)
    if doc["source"]["run"] not in present:
        raise UserError(
            f"{folder}: its source {doc['source']['run']} is not in {store.path}; allowed: the registry the trial was sent from"
        )
    held = store.db.execute(
        "SELECT status, pid FROM trials WHERE sweep = ? AND lr = ? AND seed = ?", [sweep, lr, seed]
    ).fetchone()
    if held is None or tuple(held) != ("running", os.getpid()):
        raise UserError(
            f"sweep {sweep}: trial lr {lr:g} seed {seed} is no longer this process's ({held and held[0]}); its result is not merged"
        )
    run = trial["run"]
    meta, _ = read_verified(folder / TRIALS / run)
    step = int(meta["step"])
    # The trial's last checkpoint alone travels (a finaliser scores it); rows for the others would
    # name folders that exist on the worker's disk only, so they are left out.
    doc = {**doc, "checkpoints": [c for c in doc["checkpoints"] if c["run"] != run or int(c["step"]) == step]}
    new = {r["id"] for r in doc["runs"] if r["id"] not in present}
    made: list[Path] = []
    try:
        with store.write() as w:
            write_rows(w, store, doc, new, {run: (folder / TRIALS / run, step)}, made)
            done = w.execute(
                "UPDATE trials SET status = 'finished', run = ?, val_eval = ?, val_sr = ?, val_spl = ?, "
                "started = ?, ended = ?, host = ?, error = NULL "
                "WHERE sweep = ? AND lr = ? AND seed = ? AND status = 'running' AND pid = ?",
                [
                    run,
                    trial["val_eval"],
                    trial["val_sr"],
                    trial["val_spl"],
                    trial["started"],
                    trial["ended"],
                    trial["host"],  # the node that ran it
                    sweep,
                    lr,
                    seed,
                    os.getpid(),
                ],
            ).rowcount
            if done != 1:
                raise UserError(f"sweep {sweep}: trial lr {lr:g} seed {seed} changed while it was merged")
    except BaseException:
        for path in made:
            shutil.rmtree(path, ignore_errors=True)
        raise
    return run
