"""`RUN` or `FILE.db#RUN` items of a benchmark's --runs: which registry each run is read from."""

from __future__ import annotations

from pathlib import Path


def run_refs(text: str, default_db: Path) -> list[tuple[Path, str]]:
    """Comma list -> [(registry, run id)]; a registry that does not exist ends the script with one line."""
    items = [i.strip() for i in text.split(",") if i.strip()]
    refs = [(Path(i.rpartition("#")[0]) if "#" in i else default_db, i.rpartition("#")[2]) for i in items]
    for db in {db for db, _ in refs}:
        if not db.exists():
            raise SystemExit(f"registry {db}: no such file")
    return refs
