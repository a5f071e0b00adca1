"""Seed-steps/s of several `benchmarks.train_loop` processes sharing one card: per phase, the
steps that all of them made inside the window in which every one of them was training.

    python -m benchmarks.card_share /tmp/loop_p0 /tmp/loop_p1 /tmp/loop_p2 /tmp/loop_p3

Each argument is one process's --workdir. A process's steps over time are read from its seed 0
metrics.jsonl (the step and wall-clock time of every log write) and interpolated linearly between
writes. The window of a phase opens at the latest first write (every process past its compile)
and closes at the earliest last write (none finished yet), so a process that compiled late or
ended early adds nothing that the others did not share the card with. `benchmarks/device/
train_loop.sh` with PROCESSES > 1 starts the processes and runs this on their workdirs.
"""

from __future__ import annotations

import json
import os

from absl import app, flags
import numpy as np

from benchmarks.common import markdown_table, write_json
from ptr_jax import metrics_writer

FLAGS = flags.FLAGS

PHASES = ("pretrain", "finetune")


def progress(workdir: str, phase: str) -> tuple[np.ndarray, np.ndarray]:
  """(wall-clock times, steps) of one process's log writes in one phase."""
  path = os.path.join(workdir, "seed_0", phase, metrics_writer.JSONL_FILE)
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path}: no metrics; did the process reach its {phase}?")
  records = metrics_writer.read_jsonl(path)
  if len(records) < 2:
    raise ValueError(f"{path}: {len(records)} log write(s); a window needs two per process")
  return (np.array([r["time"] for r in records], float),
          np.array([r["step"] for r in records], float))


def shared_rate(curves: list[tuple[np.ndarray, np.ndarray]]) -> dict:
  """Steps/s summed over processes inside the window that they all trained in."""
  start = max(times[0] for times, _ in curves)
  end = min(times[-1] for times, _ in curves)
  if end <= start:
    raise ValueError("the processes never trained at the same time (one finished before another "
                     "had logged its first steps); start them together or train longer")
  steps = [np.interp(end, times, done) - np.interp(start, times, done) for times, done in curves]
  return dict(processes=len(curves), window_seconds=end - start,
              steps_per_s=float(sum(steps) / (end - start)),
              per_process_steps_per_s=[float(s / (end - start)) for s in steps])


def main(argv):
  workdirs = argv[1:]
  if not workdirs:
    raise app.UsageError("give the processes' workdirs")
  rows = []
  for phase in PHASES:
    try:
      row = dict(phase=phase, seeds=FLAGS.seeds,
                 **shared_rate([progress(workdir, phase) for workdir in workdirs]))
    except (FileNotFoundError, ValueError) as error:  # the other phase may still have a window
      print(f"{phase}: no shared rate: {error}", flush=True)
      continue
    row["seed_steps_per_s"] = row["steps_per_s"] * FLAGS.seeds
    rows.append(row)
    print(json.dumps(row), flush=True)
  write_json(FLAGS.json_out, rows)
  if not rows:
    raise SystemExit("no phase had a window that every process trained in")
  print(markdown_table(
      ("phase", "processes", "seeds each", "window s", "steps/s (all)", "seed-steps/s",
       "steps/s per process"),
      [(r["phase"], r["processes"], r["seeds"], f"{r['window_seconds']:.0f}",
        f"{r['steps_per_s']:.1f}", f"{r['seed_steps_per_s']:.0f}",
        ", ".join(f"{s:.1f}" for s in r["per_process_steps_per_s"])) for r in rows]))


if __name__ == "__main__":  # flags defined here: the tests import this beside update_step's
  flags.DEFINE_integer("seeds", 1, "seeds trained together by each process (its --seeds)")
  flags.DEFINE_string("json_out", "", "also write the rows as JSON here")
  app.run(main)
