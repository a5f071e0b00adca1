"""Metric writers: JSONL, TensorBoard event files and (if installed and asked for) wandb.

The training loop takes any object with `write(step, metrics)` and `close()`; the library never
picks a tracker by itself. `make_writer(workdir)` gives the usual JSONL + TensorBoard pair:

    writer = metrics_writer.make_writer(workdir, wandb_project=None)
    writer.write(100, {"train/critic_loss": 1.5, "timer/steps_per_second": 40.0})
    writer.close()

The TensorBoard writer is a small pure-python implementation of the event-file format (TFRecord
framing with masked CRC-32C, `Event`/`Summary` protobufs with scalar `simple_value`s), because
the GPU machines have no TensorFlow and tensorboardX is not a dependency. It writes scalars only.
"""

from __future__ import annotations

import json
import math
import os
import socket
import struct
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


def _crc32c_table() -> list[int]:
  table = []
  for byte in range(256):
    crc = byte
    for _ in range(8):
      crc = (crc >> 1) ^ 0x82F63B78 if crc & 1 else crc >> 1
    table.append(crc)
  return table


_CRC32C_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
  """CRC-32C (Castagnoli), as TFRecord framing uses."""
  crc = 0xFFFFFFFF
  for byte in data:
    crc = _CRC32C_TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
  return crc ^ 0xFFFFFFFF


def _masked_crc(data: bytes) -> int:
  crc = crc32c(data)
  return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(value: int) -> bytes:
  out = bytearray()
  while True:
    byte, value = value & 0x7F, value >> 7
    out.append(byte | (0x80 if value else 0))
    if not value:
      return bytes(out)


def _length_delimited(field: int, payload: bytes) -> bytes:
  return _varint(field << 3 | 2) + _varint(len(payload)) + payload


def _event(wall_time: float, step: int, *, file_version: str | None = None,
           scalars: Sequence[tuple[str, float]] = ()) -> bytes:
  """An `Event` protobuf: wall_time (1, double), step (2, int64), file_version (3, string) or
  summary (5): repeated Summary.Value (1) {tag (1, string), simple_value (2, float)}."""
  event = _varint(1 << 3 | 1) + struct.pack("<d", wall_time)
  event += _varint(2 << 3 | 0) + _varint(step & 0xFFFFFFFFFFFFFFFF)
  if file_version is not None:
    event += _length_delimited(3, file_version.encode())
  if scalars:
    values = b"".join(_length_delimited(1, _length_delimited(1, tag.encode()) +
                                        _varint(2 << 3 | 5) + struct.pack("<f", value))
                      for tag, value in scalars)
    event += _length_delimited(5, values)
  return event


class TensorBoardWriter:
  """Scalars to `<logdir>/events.out.tfevents.<time>.<host>.<pid>`, one Event per write."""

  def __init__(self, logdir: str):
    os.makedirs(logdir, exist_ok=True)
    self.path = os.path.join(logdir, f"events.out.tfevents.{int(time.time())}."
                                     f"{socket.gethostname()}.{os.getpid()}")
    self._file = open(self.path, "ab")
    self._record(_event(time.time(), 0, file_version="brain.Event:2"))

  def _record(self, data: bytes) -> None:
    header = struct.pack("<Q", len(data))
    self._file.write(header + struct.pack("<I", _masked_crc(header)) + data +
                     struct.pack("<I", _masked_crc(data)))
    self._file.flush()

  def write(self, step: int, metrics: Metrics) -> None:
    scalars = [(name, float(value)) for name, value in sorted(metrics.items())]
    self._record(_event(time.time(), int(step), scalars=scalars))

  def close(self) -> None:
    self._file.close()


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
  """JSONL at `<workdir>/metrics.jsonl`, TensorBoard events under `<workdir>/tensorboard/`, and
  wandb when `wandb_project` is given."""
  writers: list[MetricsWriter] = [JsonlWriter(os.path.join(workdir, JSONL_FILE))]
  if tensorboard:
    writers.append(TensorBoardWriter(os.path.join(workdir, "tensorboard")))
  if wandb_project:
    writers.append(WandbWriter(wandb_project, name=wandb_name, config=wandb_config,
                               directory=workdir))
  return MultiWriter(writers)
