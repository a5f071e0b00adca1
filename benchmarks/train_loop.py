"""Training-loop throughput: steps/s of `train.train_seeds` (data, update, logging, checkpoints)
in both phases, against the update alone, for one setting per invocation.

    python -m benchmarks.train_loop --setting=sim_resnet18_shared_bf16 --seeds=3 \
        --updates_per_dispatch=10
    python -m benchmarks.train_loop --setting=tiny --steps=40 --log_every=10   # a CPU smoke run

The loop runs on random data of the simulator's shape (`benchmarks.loop`: a prior of
--prior_steps steps, a target of --target_steps), with device-resident rows (--placement=device,
the default) or host-gathered batches (--placement=host). The update alone is the same jitted
update on one batch already on the device (`benchmarks.update_step`'s timing), timed before the
loop in the same process.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time

from absl import app, flags
import jax

from benchmarks import loop
from benchmarks.common import markdown_table, time_steps, write_json
from benchmarks.settings import SETTINGS, build
from ptr_jax import dispatch

FLAGS = flags.FLAGS
flags.DEFINE_string("setting", "sim_resnet18_shared_fp32", "a name from benchmarks.settings.SETTINGS")
flags.DEFINE_integer("seeds", 1, "runs trained together as one seed-vmapped update")
flags.DEFINE_integer("steps", 600, "updates per phase")
flags.DEFINE_integer("log_every", 50, "steps between metric writes")
flags.DEFINE_integer("checkpoint_every", 300, "steps between checkpoints")
flags.DEFINE_integer("updates_per_dispatch", 1, "updates per jitted dispatch (lax.scan)")
flags.DEFINE_enum("placement", "device", ["device", "host"], "where the batches are gathered")
flags.DEFINE_enum("seed_batching", "vmap", list(dispatch.SEED_BATCHINGS),
                  "with --seeds > 1: the phases' seed_batching (`dispatch.over_seeds`)")
flags.DEFINE_integer("prior_steps", 40_000, "steps of the random prior dataset")
flags.DEFINE_integer("target_steps", 400, "steps of the random target dataset")
flags.DEFINE_bool("update_alone", True, "also time the update alone on a resident batch")
flags.DEFINE_string("workdir", "", "where the runs write (default: a temporary directory)")
flags.DEFINE_string("json_out", "", "also write the rows as JSON here")
flags.DEFINE_multi_string("set", [], "agent config override KEY=VALUE, e.g. --set=augment.enabled=False")

def update_alone() -> float:
  """Steps/s of the jitted update on one resident batch, timed before the loop and freed after,
  so that the loop's resident datasets do not share the card with it (timed after the loop, in
  the paper's setting with bf16 it came out at 34.2 steps/s where `benchmarks.update_step` gives
  48.6: H200 and H100, 2026-12-24)."""
  step, state, batch, _ = build(FLAGS.setting, FLAGS.set, seeds=FLAGS.seeds,
                                seed_batching=FLAGS.seed_batching)
  times, state, metrics = time_steps(step, state, batch, steps=20, repeats=3)
  del step, state, batch, metrics
  jax.clear_caches()
  rate = 1.0 / statistics.median(times)
  print(f"update alone: {rate:.1f} steps/s", flush=True)
  return rate


def main(argv):
  del argv
  architecture, image_size, batch_size, share_encoder, dtype = SETTINGS[FLAGS.setting]
  print(f"devices: {jax.devices()}  jax {jax.__version__}  setting {FLAGS.setting}  seeds "
        f"{FLAGS.seeds}  K {FLAGS.updates_per_dispatch}  placement {FLAGS.placement}", flush=True)
  start = time.perf_counter()
  prior, target, vocab = loop.random_datasets(image_size, FLAGS.prior_steps, FLAGS.target_steps)
  root = FLAGS.workdir or tempfile.mkdtemp(prefix="train_loop_")
  # Stage times go out as they happen, so that a call cut off mid-row still says where its time
  # went (the data, a phase's compile, its steps).
  print(f"data built: {time.perf_counter() - start:.0f} s", flush=True)
  alone = update_alone() if FLAGS.update_alone else None
  configs = [loop.experiment(FLAGS.setting, seed, steps=FLAGS.steps, log_every=FLAGS.log_every,
                             checkpoint_every=FLAGS.checkpoint_every,
                             updates_per_dispatch=FLAGS.updates_per_dispatch,
                             placement=FLAGS.placement, seed_batching=FLAGS.seed_batching,
                             overrides=FLAGS.set)
             for seed in range(FLAGS.seeds)]
  rows = []
  for phase, rate, first_interval, interval_rates, seconds in loop.time_phases(
      configs, prior, target, vocab, root):
    rows.append(dict(setting=FLAGS.setting, phase=phase, seeds=FLAGS.seeds, dtype=dtype,
                     updates_per_dispatch=FLAGS.updates_per_dispatch, placement=FLAGS.placement,
                     seed_batching=FLAGS.seed_batching,
                     loop_steps_per_s=rate, loop_seed_steps_per_s=rate * FLAGS.seeds,
                     phase_seconds=seconds, first_interval_seconds=first_interval,
                     interval_steps_per_s=[round(value, 2) for value in interval_rates],
                     elapsed_seconds=time.perf_counter() - start))
    print(json.dumps(rows[-1]), flush=True)
  if alone:
    for row in rows:
      row.update(update_steps_per_s=alone, loop_over_update=row["loop_steps_per_s"] / alone)
  write_json(FLAGS.json_out, rows)
  header = ("setting", "phase", "seeds", "K", "placement", "loop steps/s", "seed-steps/s",
            "update alone steps/s", "loop / update")
  print(markdown_table(header, [
      (r["setting"], r["phase"], f"{r['seeds']} ({r['seed_batching']})" if r["seeds"] > 1
       else r["seeds"], r["updates_per_dispatch"], r["placement"],
       f"{r['loop_steps_per_s']:.1f}", f"{r['loop_seed_steps_per_s']:.0f}",
       f"{r.get('update_steps_per_s', float('nan')):.1f}",
       f"{r.get('loop_over_update', float('nan')):.2f}") for r in rows]))


if __name__ == "__main__":
  app.run(main)
