"""Training-loop throughput: steps/s of `train.train_seeds` (data, update, logging, checkpoints)
in both phases, against the update alone, for one setting per invocation.

    python -m benchmarks.train_loop --setting=sim_resnet18_shared_bf16 --seeds=3 \
        --updates_per_dispatch=10
    python -m benchmarks.train_loop --setting=tiny --steps=40 --log_every=10   # a CPU smoke run

The data are random in-memory datasets of the simulator's shape (a prior of --prior_steps steps
in 40-step episodes over 13 tasks, a target of --target_steps steps of one more task), so the
loop does what a simulated table's run does: device-resident rows (--placement=device, the
default) or host-gathered batches (--placement=host), exact floor(B * tau) mixing in
fine-tuning (tau 0.9), metrics written as JSONL every --log_every steps, a checkpoint every
--checkpoint_every steps. The loop's rate is the median of its logged timer/steps_per_second
over every log interval but the first (which holds the compile); the update alone is the same
jitted update on one batch already on the device (`benchmarks.update_step`'s timing), timed
before the loop in the same process.
"""

from __future__ import annotations

import json
import os
import statistics
import tempfile
import time

from absl import app, flags
import jax
import ml_collections
import numpy as np

from benchmarks.common import markdown_table, time_steps, write_json
from benchmarks.settings import SETTINGS, agent_config, build
from ptr_jax import dispatch, metrics_writer, train
from ptr_jax.data import InMemoryDataset, TaskVocabulary, TransitionConfig
from ptr_jax.training_data import TrainData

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

EPISODE_STEPS = 40
PRIOR_TASKS = 13


def random_dataset(rng: np.random.Generator, steps: int, image_size: int, tasks: list[str],
                   vocab: TaskVocabulary, name: str) -> InMemoryDataset:
  """Whole 40-step episodes of random frames, states and actions, one task each; the last 3
  steps of each episode rewarded and the last terminal, as the labels of the demos are."""
  episodes = max(1, steps // EPISODE_STEPS)
  rows = episodes * EPISODE_STEPS
  starts = np.arange(episodes + 1, dtype=np.int64) * EPISODE_STEPS
  position = np.arange(rows) % EPISODE_STEPS
  last = position == EPISODE_STEPS - 1
  next_rows = np.where(last, np.arange(rows), np.arange(rows) + 1).astype(np.int64)
  task_ids = np.repeat(vocab.ids(tasks[e % len(tasks)] for e in range(episodes)), EPISODE_STEPS)
  return InMemoryDataset(
      images=rng.integers(0, 256, (rows, image_size, image_size, 3), dtype=np.uint8),
      states=rng.normal(size=(rows, 7)).astype(np.float32),
      actions=rng.uniform(-1, 1, (rows, 7)).astype(np.float32),
      rewards=np.where(position >= EPISODE_STEPS - 3, 10.0, -1.0).astype(np.float32),
      masks=(~last).astype(np.float32), next_rows=next_rows,
      task_ids=task_ids.astype(np.int32), episode_starts=starts,
      episode_keys=tuple(f"{name}/{e}#0" for e in range(episodes)), vocab=vocab,
      config=TransitionConfig(image_size=image_size))


def experiment(setting: str, seed: int) -> ml_collections.ConfigDict:
  _, _, batch_size, _, _ = SETTINGS[setting]
  config = agent_config(setting, FLAGS.set)

  def phase(tau: float) -> dict:
    return dict(num_steps=FLAGS.steps, batch_size=batch_size, tau=tau, log_every=FLAGS.log_every,
                checkpoint_every=FLAGS.checkpoint_every, max_to_keep=2,
                updates_per_dispatch=FLAGS.updates_per_dispatch,
                seed_batching=FLAGS.seed_batching)
  return ml_collections.ConfigDict(dict(
      seed=seed, agent=config, pretrain=phase(1.0), finetune=phase(0.9),
      data=dict(placement=FLAGS.placement), log=dict(wandb_project="")))


def loop_rate(workdir: str) -> tuple[float, float, list[float]]:
  """Median logged steps/s over the log intervals after the first, the first interval's seconds
  (the compile's, with its log_every steps), and every interval's steps/s in order (where the
  checkpoint writes fall: every checkpoint_every / log_every intervals)."""
  records = metrics_writer.read_jsonl(os.path.join(workdir, metrics_writer.JSONL_FILE))
  rates = [record["timer/steps_per_second"] for record in records]
  if len(rates) < 2:
    raise ValueError(f"{workdir}: fewer than two log intervals; raise --steps or lower --log_every")
  return statistics.median(rates[1:]), FLAGS.log_every / rates[0], rates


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
  tasks = [f"prior task {i}" for i in range(PRIOR_TASKS)]
  vocab = TaskVocabulary.build(tasks + ["target task"])
  rng = np.random.default_rng(0)
  prior = random_dataset(rng, FLAGS.prior_steps, image_size, tasks, vocab, "prior")
  target = random_dataset(rng, FLAGS.target_steps, image_size, ["target task"], vocab, "target")
  root = FLAGS.workdir or tempfile.mkdtemp(prefix="train_loop_")
  # Stage times go out as they happen, so that a call cut off mid-row still says where its time
  # went (the data, a phase's compile, its steps).
  print(f"data built: {time.perf_counter() - start:.0f} s", flush=True)
  alone = update_alone() if FLAGS.update_alone else None
  configs = [experiment(FLAGS.setting, seed) for seed in range(FLAGS.seeds)]
  rows = []
  for phase in ("pretrain", "finetune"):
    runs = []
    for config in configs:
      workdir = os.path.join(root, f"seed_{config.seed}", phase)
      runs.append(train.SeedRun(
          config, workdir, TrainData.from_datasets(prior, target, seed=config.seed, vocab=vocab),
          metrics_writer.make_writer(workdir, tensorboard=False),
          init_workdir=os.path.join(root, f"seed_{config.seed}", "pretrain")
          if phase == "finetune" else None))
    phase_start = time.perf_counter()
    train.train_seeds(runs, phase=phase, progress=False)
    for run in runs:
      run.writer.close()
    rate, first_interval, interval_rates = loop_rate(runs[0].workdir)
    rows.append(dict(setting=FLAGS.setting, phase=phase, seeds=FLAGS.seeds, dtype=dtype,
                     updates_per_dispatch=FLAGS.updates_per_dispatch, placement=FLAGS.placement,
                     seed_batching=FLAGS.seed_batching,
                     loop_steps_per_s=rate, loop_seed_steps_per_s=rate * FLAGS.seeds,
                     phase_seconds=time.perf_counter() - phase_start,
                     first_interval_seconds=first_interval,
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
