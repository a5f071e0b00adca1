"""Metric writers: JSONL, TensorBoard event files and (if installed and asked for) wandb.

The training loop takes any object with `write(step, metrics)` and `close()`; the library never
picks a tracker by itself. `make_writer(workdir)` gives the usual JSONL + TensorBoard pair:

    writer = metrics_writer.make_writer(workdir, wandb_project=None)
    writer.write(100, {"train/critic_loss": 1.5, "timer/steps_per_second": 40.0})
    writer.close()

TensorBoard event files are written with tensorboardX (no TensorFlow needed), scalars only. It is
optional at run time: where it is not installed (the GPU machines) `make_writer` writes JSONL alone
and says so once in the log, so training never needs an extra wheel.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import logging
import math
import os
import time
from typing import Mapping, Protocol, Sequence

Metrics = Mapping[str, float]


class MetricsWriter(Protocol):
  def write(self, step: int, metrics: Metrics) -> None: ...

  def close(self) -> None: ...


def _json_number(value: float):
  """JSON has no NaN/Inf: they are written as the strings "nan", "inf", "-inf"."""
  value = float(value)
  return value if math.isfinite(value) else str(value)


JSONL_FILE = "metrics.jsonl"  # the JSONL log's name inside a phase workdir


class JsonlWriter:
  """One line per write: {"step": s, "time": unix seconds, <metric>: value, ...}; appends, so
  a resumed run continues the same file (after `drop_rows_after` removed the rows past the step
  it resumed from)."""

  def __init__(self, path: str):
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    self.path = path
    self._file = open(path, "a", encoding="utf-8")

  def write(self, step: int, metrics: Metrics) -> None:
    record = {"step": int(step), "time": time.time()}
    record.update({name: _json_number(value) for name, value in sorted(metrics.items())})
    self._file.write(json.dumps(record) + "\n")
    self._file.flush()

  def close(self) -> None:
    self._file.close()


def drop_rows_after(path: str, step: int) -> int:
  """Removes the rows of the JSONL log at `path` whose step is past `step`, and returns how
  many: a run resumed from checkpoint `step` logs those steps again, and a run cut between two
  checkpoints had logged them already. A missing file drops nothing.

  The file is rewritten in place (truncated, not replaced), so that a JsonlWriter that has it
  open in append mode keeps writing to it.
  """
  if not os.path.exists(path):
    return 0

  def row_step(line: str) -> int | None:  # None: a line cut short by a killed run
    try:
      return int(json.loads(line)["step"])
    except (ValueError, KeyError, TypeError):
      return None

  with open(path, "r+", encoding="utf-8") as file:
    rows = [line for line in file.readlines() if line.strip()]
    kept = [line for line in rows if (row := row_step(line)) is not None and row <= step]
    if len(kept) == len(rows):
      return 0
    file.seek(0)
    file.writelines(line if line.endswith("\n") else line + "\n" for line in kept)
    file.truncate()
  return len(rows) - len(kept)


def read_jsonl(path: str) -> list[dict]:
  """The records a JsonlWriter wrote, in order."""
  with open(path, encoding="utf-8") as file:
    return [json.loads(line) for line in file if line.strip()]


class TensorBoardWriter:
  """Scalars to `<logdir>/events.out.tfevents.<time>.<host>.<pid>`, one Event per write, written
  and flushed at once (tensorboardX's synchronous EventsWriter, not its queued FileWriter, so
  that a killed run loses no logged step). Needs tensorboardX (`tensorboard_available`).

  Each file starts its scalars with a session START at its first logged step: TensorBoard then
  drops what an earlier file in the directory logged from that step on, so a run resumed from a
  checkpoint shows the steps it logs again once (as `drop_rows_after` does for the JSONL)."""

  def __init__(self, logdir: str):
    # pylint: disable=import-outside-toplevel
    from tensorboardX.event_file_writer import EventsWriter
    from tensorboardX.proto import event_pb2, summary_pb2
    os.makedirs(logdir, exist_ok=True)
    self._event, self._summary, self._session_log = (event_pb2.Event, summary_pb2.Summary,
                                                     event_pb2.SessionLog)
    self._events = EventsWriter(os.path.join(logdir, "events"), f".{os.getpid()}")
    self._started = False

  def write(self, step: int, metrics: Metrics) -> None:
    if not self._started:
      self._events.write_event(self._event(
          wall_time=time.time(), step=int(step),
          session_log=self._session_log(status=self._session_log.START)))
      self._started = True
    values = [self._summary.Value(tag=name, simple_value=float(value))
              for name, value in sorted(metrics.items())]
    self._events.write_event(self._event(wall_time=time.time(), step=int(step),
                                         summary=self._summary(value=values)))
    self._events.flush()

  def close(self) -> None:
    self._events.close()


@functools.cache
def tensorboard_available() -> bool:
  """Whether tensorboardX can be imported; logs once per process when it cannot (the GPU
  machines have neither it nor TensorFlow: their runs log to JSONL only)."""
  if importlib.util.find_spec("tensorboardX") is not None:
    return True
  logging.info("TensorBoard events skipped: tensorboardX is not installed (pip install "
               "tensorboardX); metrics go to %s only", JSONL_FILE)
  return False


class WandbWriter:
  """Logs to Weights & Biases; only built when asked for, and wandb must be installed."""

  def __init__(self, project: str, *, name: str | None = None, config: dict | None = None,
               directory: str | None = None):
    try:
      import wandb  # pylint: disable=import-outside-toplevel
    except ImportError as error:
      raise ImportError("wandb logging was asked for (a wandb project was set) but wandb is not "
                        "installed: pip install wandb, or leave the project unset") from error
    self._run = wandb.init(project=project, name=name, config=config, dir=directory,
                           resume="allow")

  def write(self, step: int, metrics: Metrics) -> None:
    self._run.log(dict(metrics), step=int(step))

  def close(self) -> None:
    self._run.finish()


class MultiWriter:
  """Writes to every writer in order."""

  def __init__(self, writers: Sequence[MetricsWriter]):
    self.writers = list(writers)

  def write(self, step: int, metrics: Metrics) -> None:
    for writer in self.writers:
      writer.write(step, metrics)

  def close(self) -> None:
    for writer in self.writers:
      writer.close()


def make_writer(workdir: str, *, tensorboard: bool = True, wandb_project: str | None = None,
                wandb_name: str | None = None, wandb_config: dict | None = None) -> MultiWriter:
  """JSONL at `<workdir>/metrics.jsonl`, TensorBoard events under `<workdir>/tensorboard/` (when
  tensorboardX is installed), and wandb when `wandb_project` is given."""
  writers: list[MetricsWriter] = [JsonlWriter(os.path.join(workdir, JSONL_FILE))]
  if tensorboard and tensorboard_available():
    writers.append(TensorBoardWriter(os.path.join(workdir, "tensorboard")))
  if wandb_project:
    writers.append(WandbWriter(wandb_project, name=wandb_name, config=wandb_config,
                               directory=workdir))
  return MultiWriter(writers)
