"""The SQLite run registry (runs, metrics, checkpoints) and checkpoint folders."""

from transfer.runs.checkpoints import Checkpoint, CheckpointError, is_complete, load_checkpoint, save_checkpoint
from transfer.runs.store import Kind, RunNotFound, RunStore, Status, code_version

__all__ = ["Checkpoint", "CheckpointError", "Kind", "RunNotFound", "RunStore", "Status", "code_version", "is_complete",
           "load_checkpoint", "save_checkpoint"]
