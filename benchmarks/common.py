"""What the throughput benchmarks share: realistic random batches, the timing loop and the
output (a markdown table to print, the rows as JSON). No flags."""

from __future__ import annotations

import json
import time

import jax
import numpy as np
from absl import flags
from ml_collections import config_flags

from ptr_jax.types import Batch


def random_batch(rng: np.random.Generator, batch_size: int, image_size: int,
                 num_tasks: int = 16) -> Batch:
  """uint8 images, rewards {-1, +10} on about 10% of rows, about 10% terminal rows."""
  shape = (batch_size, image_size, image_size, 3)
  return Batch(
      images=rng.integers(0, 256, shape, dtype=np.uint8),
      states=rng.normal(size=(batch_size, 7)).astype(np.float32),
      actions=rng.uniform(-1, 1, (batch_size, 7)).astype(np.float32),
      rewards=np.where(rng.random(batch_size) < 0.1, 10.0, -1.0).astype(np.float32),
      masks=(rng.random(batch_size) > 0.1).astype(np.float32),
      next_images=rng.integers(0, 256, shape, dtype=np.uint8),
      next_states=rng.normal(size=(batch_size, 7)).astype(np.float32),
      tasks=np.eye(num_tasks, dtype=np.float32)[rng.integers(0, num_tasks, batch_size)])


def markdown_table(header, rows) -> str:
  """A markdown table from header cells and one sequence of formatted cells per row."""
  lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
  return "\n".join(lines + ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows])


def write_json(path: str, rows, indent: int | None = 1) -> None:
  """The rows as JSON at `path` (indented; `indent=None`: on one line, for bulky rows);
  nothing when `path` is empty (the --json_out flags)."""
  if path:
    with open(path, "w") as f:
      json.dump(rows, f, indent=indent)


def time_steps(step, state, batch, *, steps: int, repeats: int, warmup: int = 3):
  """Seconds per call of `step(state, batch) -> (state, metrics)`: one value per repeat of
  `steps` calls, after `warmup` calls; the device is synchronised before each clock read.
  Returns (seconds per step for each repeat, last state, last metrics)."""
  for _ in range(warmup):
    state, metrics = step(state, batch)
  jax.block_until_ready(metrics)
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    for _ in range(steps):
      state, metrics = step(state, batch)
    jax.block_until_ready(metrics)
    times.append((time.perf_counter() - start) / steps)
  return times, state, metrics


def apply_overrides(config, overrides) -> None:
  """KEY=VALUE strings (dotted keys) onto a ConfigDict in place, parsed as the launchers parse
  `--config.KEY=VALUE` (ml_collections' config_flags: each value by its field's type; an unknown
  field is a KeyError, a value of the wrong type or a missing value an absl flags.Error)."""
  argv = ["overrides"] + [f"--config.{override}" for override in overrides]
  flag_values = flags.FlagValues()
  config_flags.DEFINE_config_dict("config", config, flag_values=flag_values, lock_config=False,
                                  sys_argv=argv)
  flag_values(argv)
