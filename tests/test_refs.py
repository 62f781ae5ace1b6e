"""transfer.runs.refs: RUN and RUN:STEP, `latest` or a step, and which runs may be a source."""

from __future__ import annotations

import hashlib
import json

import pytest

from transfer.errors import UserError
from transfer.runs import refs
from transfer.runs.store import RunStore


def _store_with_checkpoints(tmp_path, steps: list[int]) -> tuple[RunStore, str]:
    store = RunStore.open(tmp_path / "runs.db")
    run = store.create_run("pretrain", {"model": {"backbone": "random_cnn"}}, 0)
    for step in steps:  # complete folders: a meta.json whose listed files match their hashes
        folder = tmp_path / f"step-{step}"
        folder.mkdir()
        blobs = {"model.safetensors": b"m", "optimizer.pt": b"o", "config.json": b"{}"}
        for name, data in blobs.items():
            (folder / name).write_bytes(data)
        (folder / "meta.json").write_text(
            json.dumps(
                {
                    "format": 1,
                    "step": step,
                    "sha256": {n: hashlib.sha256(d).hexdigest() for n, d in blobs.items()},
                }
            )
        )
        store.add_checkpoint(run, step, folder, {})
    return store, run


def test_a_ref_splits_into_run_and_step() -> None:
    assert refs.split_ref("r-1:500") == ("r-1", "500")
    assert refs.split_ref("r-1") == ("r-1", "")
    assert refs.run_of("r-1:500") == refs.run_of("r-1") == "r-1"


def test_latest_or_a_step_chooses_a_checkpoint_and_a_bad_one_names_the_allowed(tmp_path) -> None:
    store, run = _store_with_checkpoints(tmp_path, [100, 200])
    assert refs.choose_checkpoint(store, run, "latest", "x")["step"] == 200
    assert refs.choose_checkpoint(store, run, "", "x")["step"] == 200
    assert refs.choose_checkpoint(store, run, "100", "x")["step"] == 100
    with pytest.raises(UserError, match=r"^--from r: no checkpoint at step 150; allowed: latest, 100, 200$"):
        refs.choose_checkpoint(store, run, "150", "--from r")
    with pytest.raises(
        UserError, match=r"checkpoint 'soon' is not 'latest' or a step; allowed: latest, 100, 200"
    ):
        refs.choose_checkpoint(store, run, "soon", "run x")


def test_no_complete_checkpoint_and_unfinished_sources_are_refused(tmp_path) -> None:
    store, run = _store_with_checkpoints(tmp_path, [])
    with pytest.raises(UserError, match="no complete checkpoint"):
        refs.choose_checkpoint(store, run, "latest", f"run {run}")
    with pytest.raises(UserError, match="a running pretrain run; allowed: a finished pretrain run"):
        refs.source_checkpoint(store, run)


def test_an_oracle_source_is_refused_unless_allowed() -> None:
    row = {"id": "r-1", "config": {"model": {"backbone": "semantic_oracle"}}}
    with pytest.raises(UserError, match="privileged perception .* pass --allow-oracle"):
        refs.refuse_oracle(row, allow=False)
    refs.refuse_oracle(row, allow=True)
    refs.refuse_oracle({"id": "r-2", "config": {"model": {"backbone": "sem_cnn"}}}, allow=False)
