"""TensorBoard event files of a training run, so that a run can be watched live and runs
compared side by side (``tensorboard --logdir runs/``).

They hold the numbers of ``metrics.jsonl`` and nothing else: every numeric field of an
epoch's line at the step that line names (``epoch/*``, ``val/*``, ``val_doppler/*``), the
per-step records the line keeps under ``steps`` (``train/*``, every ``log_every`` steps),
and, once, the run's config, commit and data as text.

Records are written by this process in TensorBoard's own format (tensorboard's
``RecordWriter`` and summary protos), synchronously and unbuffered: the library's writer
thread would report a full disk as a traceback of its own, later. A resumed run writes a
new file that opens with a ``SessionLog.START`` at its first step, which makes TensorBoard
drop what an interrupted run wrote past its checkpoint, so no step is shown twice.
"""

from __future__ import annotations

import json
import os
import socket
import time
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace

from diff_model.config import TrainConfig
from diff_model.training.checkpoint import TrainingError
from mmflow_data.errors import describe_os_error
from mmflow_data.files import OutputError, open_in_place

#: The event folder inside a run folder, unless ``--log-dir`` names another.
EVENTS_DIR = "tb"
#: TensorBoard reads the files of a folder whose names hold this, in name order.
EVENTS_PREFIX = "events.out.tfevents."
#: Fields of a metrics line that are not curves: the x axis, the step records, and counts
#: that only say where the run is (its epoch, processes, samples seen, validation pairs).
NOT_SCALARS = ("step", "steps", "epoch", "world_size", "samples_seen", "val_samples")


def tensorboard_api() -> SimpleNamespace:
    """What this module uses of tensorboard (its protos, record writer and text summary);
    TrainingError when the package is missing, which a run checks before it starts."""
    try:
        # deferred: a missing package must be this one line at the start of a run, not an import error
        from tensorboard.compat.proto.event_pb2 import Event, SessionLog
        from tensorboard.compat.proto.summary_pb2 import Summary
        from tensorboard.summary.writer.record_writer import RecordWriter
        from torch.utils.tensorboard.summary import text
    except ImportError:
        raise TrainingError(
            "TensorBoard logging needs the 'tensorboard' package: pip install tensorboard, or pass --no-tensorboard"
        ) from None
    return SimpleNamespace(Event=Event, SessionLog=SessionLog, Summary=Summary, RecordWriter=RecordWriter, text=text)


def scalar_tag(key: str, group: str = "epoch") -> str:
    """The TensorBoard tag of a metrics field: ``val_doppler_*`` and ``val_*`` under their
    own groups (``val_doppler/epe3d_mm``), anything else under ``group``."""
    for prefix in ("val_doppler", "val"):
        if key.startswith(prefix + "_"):
            return f"{prefix}/{key[len(prefix) + 1 :]}"
    return f"{group}/{key}"


def numeric_fields(record: dict) -> dict[str, float]:
    """The int and float fields of a metrics record (not bools, lists or strings), less
    ``NOT_SCALARS``."""
    return {
        k: float(v)
        for k, v in record.items()
        if k not in NOT_SCALARS and isinstance(v, (int, float)) and not isinstance(v, bool)
    }


def epoch_scalars(line: dict) -> dict[str, float]:
    """The scalars of one ``metrics.jsonl`` line by tag."""
    return {scalar_tag(k): v for k, v in numeric_fields(line).items()}


def step_scalars(record: dict) -> dict[str, float]:
    """The scalars of one per-step record (``train/loss``, ``train/lr``, ...) by tag."""
    return {f"train/{k}": v for k, v in numeric_fields(record).items()}


def run_text(cfg: TrainConfig, commit: str | None, data: dict) -> dict[str, str]:
    """The run's description as TensorBoard text (markdown): its config, commit and data."""
    return {
        "run/config": "```json\n" + json.dumps(asdict(cfg), indent=2, default=str) + "\n```",
        "run/commit": commit or "unknown (not a git checkout)",
        "run/data": "\n".join(f"- {k}: {v}" for k, v in data.items()),
    }


def check_events_folder(folder: Path) -> None:
    """OutputError unless ``folder`` is a folder of its own or absent: never a symlink
    (into an input or elsewhere) or a file."""
    if folder.is_symlink():
        raise OutputError(f"{folder}: the TensorBoard log folder is a symlink; name a folder of its own")
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"{folder}: the TensorBoard log folder is a file; name a folder")


class EventLog:
    """One event file of a run, opened in ``folder`` at ``first_step`` (the step the run
    continues from, 1 for a new run): every write is on disk when it returns."""

    def __init__(self, folder: Path | str, first_step: int):
        self._tb = tb = tensorboard_api()
        self.folder = Path(folder)
        check_events_folder(self.folder)
        self.path = self.folder / self._file_name()
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            fd = open_in_place(self.path, os.O_WRONLY | os.O_APPEND | os.O_EXCL)
        except OSError as exc:
            raise TrainingError(describe_os_error(exc, self.path)) from None
        self._file = os.fdopen(fd, "ab", buffering=0)
        self._records = tb.RecordWriter(self._file)
        self._write(tb.Event(wall_time=time.time(), file_version="brain.Event:2"))
        start = tb.SessionLog(status=tb.SessionLog.START)
        self._write(tb.Event(wall_time=time.time(), step=first_step, session_log=start))

    def _file_name(self) -> str:
        """TensorBoard's name pattern, with a time that sorts after every file already
        here, so a resumed run's START is read after what it replaces."""
        stamps = [0]
        for p in self.folder.glob(EVENTS_PREFIX + "*") if self.folder.is_dir() else ():
            head = p.name[len(EVENTS_PREFIX) :].split(".", 1)[0]
            stamps.append(int(head) if head.isdigit() else 0)
        stamp = max(int(time.time()), max(stamps) + 1)
        return f"{EVENTS_PREFIX}{stamp:010d}.{socket.gethostname()}.{os.getpid()}.mmflow"

    def _write(self, event) -> None:
        try:
            self._records.write(event.SerializeToString())
        except OSError as exc:
            self.close()
            raise TrainingError(
                f"{describe_os_error(exc, self.path)}: TensorBoard logging stopped the run; the checkpoint of the "
                "last finished epoch is intact (free space and pass --resume, or pass --no-tensorboard)"
            ) from None

    def scalars(self, step: int, values: dict[str, float]) -> None:
        """One event of ``values`` (tag -> number) at ``step``."""
        value = [self._tb.Summary.Value(tag=tag, simple_value=float(v)) for tag, v in values.items()]
        self._write(self._tb.Event(wall_time=time.time(), step=step, summary=self._tb.Summary(value=value)))

    def text(self, step: int, texts: dict[str, str]) -> None:
        """TensorBoard's text plugin entries (tag -> markdown) at ``step``."""
        for tag, body in texts.items():
            self._write(self._tb.Event(wall_time=time.time(), step=step, summary=self._tb.text(tag, body)))

    def close(self) -> None:
        if not self._file.closed:
            try:
                self._file.close()
            except OSError:
                pass  # unbuffered: nothing is left to write
