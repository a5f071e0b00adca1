"""Learner throughput: update steps/s, ms/step, FLOPs/step and the fraction of the card's peak.

    python -m benchmarks.update_step                       # the paper's setting + bf16 batches
    python -m benchmarks.update_step --settings=tiny       # a CPU smoke run

FLOPs are counted on the lowered (pre-optimisation) HLO: after GPU compilation XLA's cost
analysis no longer counts the convolutions that it hands to cuDNN, and on a GPU machine the count
comes from a CPU-only child process (`lowered_flops`, `start_cpu_count`). Batches are random but
realistic (uint8 images, rewards on a few steps) and already on the device, so the numbers measure
the update step alone.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile

from absl import app, flags
import jax
import numpy as np

from benchmarks.common import markdown_table, time_steps, write_json
from benchmarks.settings import GROUPS, SETTINGS, build
from ptr_jax import dispatch

FLAGS = flags.FLAGS
flags.DEFINE_string("settings", "paper", "paper | tiny | comma-separated names from SETTINGS")
flags.DEFINE_integer("steps", 50, "timed steps per repeat")
flags.DEFINE_integer("repeats", 5, "timed repeats (the median is reported)")
flags.DEFINE_float("peak_tflops_fp32", 494.7, "card peak for float32 work (H100 SXM dense TF32)")
flags.DEFINE_float("peak_tflops_bf16", 989.4, "card peak for bfloat16 work (H100 SXM dense)")
flags.DEFINE_string("json_out", "", "also write the rows as JSON here")
flags.DEFINE_bool("flops_only", False, "count FLOPs per step on the lowered HLO, time nothing")
flags.DEFINE_integer("seeds", 1, "agents trained together by one seed-vmapped update (each "
                     "timed step then advances every seed by one update)")
flags.DEFINE_enum("seed_batching", "vmap", list(dispatch.SEED_BATCHINGS),
                  "with --seeds > 1: one vmapped update (grouped convolutions) or the update "
                  "written out per seed (dense ones; `dispatch.over_seeds`); the FLOPs are the same")
flags.DEFINE_multi_string("set", [], "agent config override KEY=VALUE applied to every setting, "
                          "e.g. --set=encoder.norm=none --set=augment.enabled=False")

def lowered_flops(lowered) -> float:
  """FLOPs of one step from the lowered, pre-optimisation HLO; NaN where the backend's cost
  analysis gives no count (on GPU, jax 0.11.2, H100 and H200; in a GPU process a lowering for
  the CPU platform came back without a count too, 2026-12-21)."""
  return float((lowered.cost_analysis() or {}).get("flops", float("nan")))


def start_cpu_count(name: str, seeds: int, overrides) -> tuple[subprocess.Popen, str]:
  """Counts one setting's FLOPs in a CPU-only child process (`--flops_only` with
  JAX_PLATFORMS=cpu), started before the device timing so that its lowering overlaps it; read
  the count with `finish_cpu_count(*started)`."""
  handle, path = tempfile.mkstemp(suffix=".json")
  os.close(handle)
  command = [sys.executable, "-m", "benchmarks.update_step", "--flops_only",
             f"--settings={name}", f"--seeds={seeds}", f"--json_out={path}",
             *(f"--set={override}" for override in overrides)]
  child = subprocess.Popen(command, env={**os.environ, "JAX_PLATFORMS": "cpu"},
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
  return child, path


def finish_cpu_count(child: subprocess.Popen, path: str) -> float:
  try:
    _, stderr = child.communicate()
    if child.returncode != 0:
      raise RuntimeError(f"the CPU FLOP count failed ({child.returncode}):\n{stderr[-2000:]}")
    with open(path) as f:
      return 1e12 * json.load(f)[0]["tflop_per_step"]
  finally:
    os.remove(path)


def measure(name: str) -> dict:
  architecture, image_size, batch_size, share_encoder, dtype = SETTINGS[name]
  step, state, batch, _ = build(name, FLAGS.set, FLAGS.seeds, FLAGS.seed_batching)
  lowered = step.lower(state, batch)
  flops = lowered_flops(lowered)
  if FLAGS.flops_only:
    return dict(setting=name, architecture=architecture, image=image_size, batch=batch_size,
                share_encoder=share_encoder, dtype=dtype, seeds=FLAGS.seeds,
                tflop_per_step=flops / 1e12)
  cpu_count = None if flops > 0 else start_cpu_count(name, FLAGS.seeds, FLAGS.set)
  times, state, metrics = time_steps(lowered.compile(), state, batch, steps=FLAGS.steps,
                                     repeats=FLAGS.repeats)
  seconds = statistics.median(times)
  if cpu_count is not None:
    flops = finish_cpu_count(*cpu_count)
  peak = FLAGS.peak_tflops_bf16 if dtype == "bfloat16" else FLAGS.peak_tflops_fp32
  achieved = flops / seconds / 1e12
  if not np.all(np.isfinite(np.asarray(metrics["critic_loss"]))):
    raise FloatingPointError(f"{name}: non-finite critic loss")
  return dict(setting=name, architecture=architecture, image=image_size, batch=batch_size,
              share_encoder=share_encoder, dtype=dtype, overrides=list(FLAGS.set),
              seeds=FLAGS.seeds, seed_batching=FLAGS.seed_batching, steps_per_s=1.0 / seconds,
              seed_steps_per_s=FLAGS.seeds / seconds,
              ms_per_step=1e3 * seconds, spread_ms=1e3 * (max(times) - min(times)),
              tflop_per_step=flops / 1e12, achieved_tflops=achieved,
              fraction_of_peak=achieved / peak,
              samples_per_s=FLAGS.seeds * batch_size / seconds)


def main(argv):
  del argv
  names = GROUPS.get(FLAGS.settings) or FLAGS.settings.split(",")
  print(f"devices: {jax.devices()}  jax {jax.__version__}  overrides {FLAGS.set}")
  rows = []
  for name in names:
    row = measure(name)
    rows.append(row)
    print(json.dumps(row), flush=True)
  write_json(FLAGS.json_out, rows)
  if FLAGS.flops_only:
    return
  header = ("setting", "steps/s", "ms/step", "spread ms", "TFLOP/step", "TFLOP/s", "of peak")
  print(markdown_table(header, [
      (r["setting"] + (f" x {r['seeds']} seeds ({r['seed_batching']})" if r["seeds"] > 1 else ""),
       f"{r['steps_per_s']:.1f}", f"{r['ms_per_step']:.2f}", f"{r['spread_ms']:.2f}",
       f"{r['tflop_per_step']:.2f}", f"{r['achieved_tflops']:.0f}",
       f"{100 * r['fraction_of_peak']:.0f}%") for r in rows]))


if __name__ == "__main__":
  app.run(main)
