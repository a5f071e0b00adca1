"""The whole training loop on random data of the simulator's shape, timed phase by phase: what
`benchmarks.train_loop` (one device, seeds) and `benchmarks.scaling` (data parallel, one or
several processes) measure. No flags.

The data are random in-memory datasets (a prior in 40-step episodes over 13 tasks, a target of
one more task), so the loop does what a simulated table's run does: device-resident rows or
host-gathered batches, exact floor(B * tau) mixing in fine-tuning (tau 0.9), metrics written as
JSONL every `log_every` steps, a checkpoint every `checkpoint_every` steps. A phase's rate is the
median of its logged timer/steps_per_second over every log interval but the first (which holds
the compile).
"""

from __future__ import annotations

import os
import statistics
import time

import jax
import ml_collections
import numpy as np

from benchmarks.settings import SETTINGS, agent_config
from ptr_jax import metrics_writer, train
from ptr_jax.data import InMemoryDataset, TaskVocabulary, TransitionConfig
from ptr_jax.training_data import host_data

EPISODE_STEPS = 40
PRIOR_TASKS = 13
PHASE_TAUS = {"pretrain": 1.0, "finetune": 0.9}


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


def random_datasets(image_size: int, prior_steps: int, target_steps: int):
  """(prior, target, vocab): the random datasets of one run, the same in every process."""
  tasks = [f"prior task {i}" for i in range(PRIOR_TASKS)]
  vocab = TaskVocabulary.build(tasks + ["target task"])
  rng = np.random.default_rng(0)
  prior = random_dataset(rng, prior_steps, image_size, tasks, vocab, "prior")
  target = random_dataset(rng, target_steps, image_size, ["target task"], vocab, "target")
  return prior, target, vocab


def experiment(setting: str, seed: int, *, steps: int, log_every: int, checkpoint_every: int,
               updates_per_dispatch: int = 1, placement: str = "device",
               seed_batching: str = "vmap", overrides=(), batch_size: int = 0,
               mesh: dict | None = None) -> ml_collections.ConfigDict:
  """The experiment config of one seed: both phases of `steps` updates at the setting's batch
  (or `batch_size`), and config.mesh from `mesh` (train.py's fields) when given."""
  batch_size = batch_size or SETTINGS[setting][2]

  def phase(name: str) -> dict:
    return dict(num_steps=steps, batch_size=batch_size, tau=PHASE_TAUS[name],
                log_every=log_every, checkpoint_every=checkpoint_every, max_to_keep=2,
                updates_per_dispatch=updates_per_dispatch, seed_batching=seed_batching)
  config = dict(seed=seed, agent=agent_config(setting, overrides), pretrain=phase("pretrain"),
                finetune=phase("finetune"), data=dict(placement=placement),
                log=dict(wandb_project=""))
  if mesh is not None:
    config["mesh"] = dict(mesh)
  return ml_collections.ConfigDict(config)


def loop_rate(workdir: str, log_every: int) -> tuple[float, float, list[float]]:
  """Median logged steps/s over the log intervals after the first, the first interval's seconds
  (the compile's, with its log_every steps), and every interval's steps/s in order (where the
  checkpoint writes fall: every checkpoint_every / log_every intervals)."""
  records = metrics_writer.read_jsonl(os.path.join(workdir, metrics_writer.JSONL_FILE))
  rates = [record["timer/steps_per_second"] for record in records]
  if len(rates) < 2:
    raise ValueError(f"{workdir}: fewer than two log intervals; raise --steps or lower --log_every")
  return statistics.median(rates[1:]), log_every / rates[0], rates


def time_phases(configs, prior, target, vocab, root: str):
  """Trains `configs` (seeds of one experiment: one run, or several as one update) through both
  phases in `root`/seed_<seed>/<phase>; yields per phase (phase, median steps/s, first interval
  seconds, every interval's steps/s, the phase's seconds). The metrics are written on process 0
  only (on several hosts every process trains, one writes)."""
  log_every = configs[0].pretrain.log_every
  for phase in ("pretrain", "finetune"):
    runs = []
    for config in configs:
      workdir = os.path.join(root, f"seed_{config.seed}", phase)
      writer = (metrics_writer.make_writer(workdir, tensorboard=False)
                if jax.process_index() == 0 else None)
      runs.append(train.SeedRun(
          config, workdir, host_data(prior, target, seed=config.seed, vocab=vocab), writer,
          init_workdir=os.path.join(root, f"seed_{config.seed}", "pretrain")
          if phase == "finetune" else None))
    start = time.perf_counter()
    train.train_seeds(runs, phase=phase, progress=False)
    seconds = time.perf_counter() - start
    for run in runs:
      if run.writer is not None:
        run.writer.close()
    if jax.process_index() == 0:
      yield (phase, *loop_rate(runs[0].workdir, log_every), seconds)
    else:
      yield phase, None, None, [], seconds
