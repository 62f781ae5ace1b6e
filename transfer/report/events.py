"""A run's TensorBoard view: event files beside the registry, under tensorboard/, one folder a run.

The registry stays the source of truth; these files are a view of it that TensorBoard reads while a
run trains (`tensorboard --logdir <the registry's folder>`). They hold the scalars the registry holds,
under the same names and steps, the val scores of each evaluation of the run, the codebook's code
usage as a histogram, and the run's label as text. Only the process that writes the registry (rank
0) writes them. Written with the `tensorboard` package's own event writer and protos: no torch, so
that `transfer tensorboard` (which only reads the registry) stays as light as `export`.

A resumed run first writes, again, what the registry holds up to the step it resumes from, behind
a purge marker at its first step: TensorBoard's readers then drop what the killed process wrote
(including steps past its last checkpoint, trained again now), so no step shows twice.
"""

from __future__ import annotations

import math
import re
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path

from tensorboard.compat.proto import event_pb2, summary_pb2, tensor_pb2, tensor_shape_pb2, types_pb2
from tensorboard.summary.writer.event_file_writer import EventFileWriter

from transfer.errors import UserError
from transfer.report.collect import adapted_label, finetuned_label, model_key
from transfer.runs.store import RunStore

EVENTS = "tensorboard"
USAGE = "codebook/usage"  # an evaluation summary's per-code usage, drawn as a histogram
# Keep a folder name well inside a file name's 255 bytes.
_NAME_CHARS = 120


def events_root(db: Path | str) -> Path:
    """Where every run's event folder lives: beside the registry, in tensorboard/."""
    return Path(db).resolve().parent / EVENTS


def folder_name(run: str, label: str) -> str:
    """`<run id> <label>`, what TensorBoard lists the run as; characters a path cannot hold become '_'."""
    clean = re.sub(r"[/\\\x00-\x1f]", "_", label).strip()
    return f"{run} {clean}"[:_NAME_CHARS].rstrip()


def find_folder(db: Path | str, run: str) -> Path | None:
    """The run's event folder, if it has one (whatever label it was named with)."""
    root = events_root(db)
    if not root.is_dir():
        return None
    found = sorted(
        p for p in root.iterdir() if p.is_dir() and (p.name == run or p.name.startswith(run + " "))
    )
    return found[0] if found else None


def has_events(folder: Path | None) -> bool:
    return folder is not None and any(folder.glob("events.out.tfevents.*"))


def _scalar(tag: str, value: float) -> summary_pb2.Summary.Value:
    return summary_pb2.Summary.Value(tag=tag, simple_value=float(value))


def _text(tag: str, text: str) -> summary_pb2.Summary.Value:
    tensor = tensor_pb2.TensorProto(
        dtype=types_pb2.DT_STRING,
        string_val=[text.encode()],
        tensor_shape=tensor_shape_pb2.TensorShapeProto(dim=[tensor_shape_pb2.TensorShapeProto.Dim(size=1)]),
    )
    meta = summary_pb2.SummaryMetadata(plugin_data=summary_pb2.SummaryMetadata.PluginData(plugin_name="text"))
    return summary_pb2.Summary.Value(tag=tag, metadata=meta, tensor=tensor)


def usage_histogram(usage: Sequence[float]) -> summary_pb2.HistogramProto:
    """Code usage as TensorBoard's histogram: bucket k (from k to k + 1) holds code k's share."""
    shares = [float(u) for u in usage]
    return summary_pb2.HistogramProto(
        min=0.0,
        max=float(len(shares)),
        num=sum(shares),
        sum=sum(k * s for k, s in enumerate(shares)),
        sum_squares=sum(k * k * s for k, s in enumerate(shares)),
        bucket_limit=[float(k + 1) for k in range(len(shares))],
        bucket=shares,
    )


class RunEvents:
    """The open event file of one run; `purge_step`: drop what earlier files hold from that step on."""

    def __init__(self, folder: Path, purge_step: int | None = None, flush_secs: float = 10.0) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        self.folder = folder
        self._writer = EventFileWriter(str(folder), flush_secs=flush_secs)
        if purge_step is not None:
            # What torch's SummaryWriter(purge_step=...) writes: a restart at that step.
            self._event(
                event_pb2.Event(
                    step=purge_step, session_log=event_pb2.SessionLog(status=event_pb2.SessionLog.START)
                )
            )

    def _event(self, event: event_pb2.Event) -> None:
        self._writer.add_event(event)

    def _summary(self, step: int, values: list[summary_pb2.Summary.Value]) -> None:
        if values:
            self._event(event_pb2.Event(step=int(step), summary=summary_pb2.Summary(value=values)))

    def scalars(self, step: int, values: dict[str, float]) -> None:
        """One registry metrics row: every number under its registry name (NaN stays NaN, as there)."""
        self._summary(step, [_scalar(k, v) for k, v in sorted(values.items()) if isinstance(v, int | float)])

    def usage(self, step: int, usage: Sequence[float]) -> None:
        self._summary(step, [summary_pb2.Summary.Value(tag=USAGE, histo=usage_histogram(usage))])

    def text(self, step: int, tag: str, text: str) -> None:
        self._summary(step, [_text(tag, text)])

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()  # flushes

    def __enter__(self) -> RunEvents:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def by_step(rows: Iterable[dict]) -> dict[int, dict[str, float]]:
    """Registry metric rows ({step, name, value}) grouped by step."""
    out: dict[int, dict[str, float]] = defaultdict(dict)
    for r in rows:
        value = r["value"]
        out[int(r["step"])][r["name"]] = math.nan if value is None else float(value)
    return dict(out)


# --- the registry's side: what a run's view holds -------------------------------------------------


def run_label(store: RunStore, run: str) -> tuple[str, str]:
    """(the short name TensorBoard lists, the full label) of a pretrain or adapt run."""
    row = store.get(run)
    key = model_key(store, run)
    adapt = row["config"].get("adapt")
    if not adapt:
        return key.name, key.label
    # the folder names the fine-tuned parts; their switches are in the full label
    short = finetuned_label(adapt["trainable"], adapt.get("frozen", ()))
    return f"{key.name}, {short}", f"{key.label}, {adapted_label(row['config'])}"


def score_tags(own: str, domain: str, split: str) -> str:
    """The tag prefix of an evaluation's scores: `val` for the run's own domain (`own`) and val split
    (the curve people watch), else `<split>/<domain>` (a zero-shot score, a test score)."""
    return split if (domain, split) == (own, "val") else f"{split}/{domain}"


def _own_domain(store: RunStore, run: str) -> str:
    return str(store.get(run)["config"]["domain"]["name"])


def _eval_points(store: RunStore, run: str) -> list[tuple[int, str, dict]]:
    """(step, tag prefix, summary) of every finished evaluation of `run`, oldest first."""
    out, own = [], _own_domain(store, run)  # read once, not once an evaluation
    for row in store.list_runs("eval"):
        c = row["config"]
        if c.get("run") == run and row["status"] == "finished" and row["summary"]:
            out.append((int(c["checkpoint"]), score_tags(own, c["domain"], c["split"]), row["summary"]))
    return sorted(out, key=lambda p: p[0])


def write_scores(events: RunEvents, step: int, prefix: str, summary: dict) -> None:
    events.scalars(step, {f"{prefix}/{k}": summary[k] for k in ("success_rate", "spl") if k in summary})
    if summary.get(USAGE):
        events.usage(step, summary[USAGE])


def replay(store: RunStore, run: str, events: RunEvents, until: int | None = None) -> int:
    """Write what the registry holds of `run` (up to step `until`): its label, its metrics, its
    evaluations. Returns the number of metric steps written."""
    _, label = run_label(store, run)
    events.text(0, "label", label)
    steps = by_step(store.metrics(run))
    written = 0
    for step in sorted(steps):
        if until is None or step <= until:
            events.scalars(step, steps[step])
            written += 1
    for step, prefix, summary in _eval_points(store, run):
        if until is None or step <= until:
            write_scores(events, step, prefix, summary)
    return written


def open_events(store: RunStore, run: str, resumed_at: int | None) -> RunEvents | None:
    """The event file a training process writes (None for an in-memory registry). A resumed run
    replays the registry up to its checkpoint behind a purge at step 0 (the module's docstring)."""
    if store.path is None:
        return None
    folder = find_folder(store.path, run)
    if folder is None:
        folder = events_root(store.path) / folder_name(run, run_label(store, run)[0])
    if resumed_at is None and not has_events(folder):
        events = RunEvents(folder)
        events.text(0, "label", run_label(store, run)[1])
        return events
    events = RunEvents(folder, purge_step=0)
    replay(store, run, events, until=resumed_at)
    return events


def append_eval(store: RunStore, run: str, step: int, domain: str, split: str, summary: dict) -> None:
    """An evaluation of `run`'s checkpoint `step`, added to the run's view where it has one (a run
    without event files gets them whole from `transfer tensorboard`)."""
    if store.path is None:
        return
    folder = find_folder(store.path, run)
    if folder is None or not has_events(folder):
        return
    with RunEvents(folder) as events:
        write_scores(events, step, score_tags(_own_domain(store, run), domain, split), summary)


def backfill(store: RunStore, runs: Sequence[str]) -> list[tuple[str, Path | None, int]]:
    """`transfer tensorboard`: event files, from the registry alone, for each of `runs` (pretrain or
    adapt runs) that has none yet. Returns (run, its folder or None where it had files, steps written);
    every run is checked before any file is written."""
    if store.path is None:
        raise UserError("event files live beside a registry file; allowed: --db PATH, not :memory:")
    for run in runs:
        kind = store.get(run)["kind"]  # an unknown id fails here, one line
        if kind not in ("pretrain", "adapt"):
            raise UserError(
                f"run {run} is an {kind} run; allowed: pretrain or adapt runs (an evaluation's scores go to the run it scored)"
            )
    out: list[tuple[str, Path | None, int]] = []
    for run in dict.fromkeys(runs):
        folder = find_folder(store.path, run)
        if has_events(folder):
            out.append((run, None, 0))
            continue
        folder = folder or events_root(store.path) / folder_name(run, run_label(store, run)[0])
        with RunEvents(folder) as events:
            out.append((run, folder, replay(store, run, events)))
    return out
