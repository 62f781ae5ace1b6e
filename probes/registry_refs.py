"""`RUN` or `FILE.db#RUN` items of a probe's --runs: which registry each run is read from;
and the agent a probe's --agent names."""

from __future__ import annotations

from pathlib import Path

from transfer.jobs import evaluation
from transfer.learn.policy import EmbCLIPPolicy
from transfer.runs.shipped import resolve_shipped
from transfer.runs.store import RunStore


def run_refs(text: str, default_db: Path) -> list[tuple[Path, str]]:
    """Comma list -> [(registry, run id)]; a registry that does not exist ends the script with one line."""
    items = [i.strip() for i in text.split(",") if i.strip()]
    refs = [(Path(i.rpartition("#")[0]) if "#" in i else default_db, i.rpartition("#")[2]) for i in items]
    for db in {db for db, _ in refs}:
        if not db.exists():
            raise SystemExit(f"registry {db}: no such file")
    return refs


def load_agent(ref: str, scratch: Path) -> tuple[EmbCLIPPolicy, int]:
    """A run's latest policy (`DB#RUN`) or a shipped agent's (`pretrained:NAME`, imported into a
    scratch registry as `transfer eval --run` imports it, its hashes checked), and its frame size."""
    db, _, run = ref.rpartition("#") if "#" in ref else (str(scratch / "runs.db"), "", ref)
    store = RunStore.open(Path(db))
    policy, cfg, _ = evaluation.load_run_policy(store, resolve_shipped(store, run))
    return policy, cfg.domain.resolution
