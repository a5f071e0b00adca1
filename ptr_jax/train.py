"""The PTR training loop: pre-training, fine-tuning and every baseline, resumable from its workdir.

    data = train.TrainData.from_datasets(prior_dataset, target_dataset, seed=config.seed)
    writer = metrics_writer.make_writer(workdir)
    result = train.train(config, workdir, data=data, phase="pretrain", writer=writer)
    result = train.train(config, finetune_workdir, data=data, phase="finetune", writer=writer,
                         init_workdir=workdir)

`config` is an experiment config (`experiments/configs/`): `seed`, `agent` (an agent config,
`ptr_jax.agents.configs`) and one sub-dict per phase, `pretrain` and `finetune`, each with
  num_steps         updates in this phase
  batch_size        transitions per update
  tau               prior fraction of every batch: 1 = prior only (pre-training, zero-shot),
                    0 < tau < 1 = floor(B * tau) prior rows + the rest target rows (fine-tuning,
                    joint training), 0 = target only
  log_every         steps between metric writes (the only steps that copy metrics to the host)
  checkpoint_every  steps between checkpoints (the last step is always saved)
  max_to_keep       checkpoints kept (0 keeps all; fine-tuning keeps all for selection)

Phases. "pretrain" starts from fresh parameters (seeded by config.seed). "finetune" continues
the very same AgentState (parameters, targets, optimiser moments, rng, step counter) from the
latest checkpoint of `init_workdir`, after `checkpoints.check_compatible` accepted the agent
config, task vocabulary, action bounds and image size. Joint training (COG, BC joint) and
target-only training are "pretrain" with tau < 1.

Resuming. If `workdir` holds a checkpoint, the run continues from the latest one: state, data
sampler positions and step; the same command therefore ends, on CPU with a fixed seed, with the
parameters of an uninterrupted run. The resumed config's seed, agent and this phase's entry must
match the checkpoint's, except for the loop lengths and logging (`RESUMABLE_KEYS`); the data are
checked by their fingerprint, and the other entries (data paths, eval, mesh, log) may change.

Non-finite values. Every step records, on device, the first step at which each metric became
NaN or Inf; log and checkpoint steps check the record, so a broken run raises
`NonFiniteMetricsError` naming the metric and the step, before it could save a broken state:
the last good checkpoint stays the latest.

Devices. `config.mesh` (optional; `parallel.mesh_from_config`) selects data parallelism: with
num_devices 1 (the default) on one host, or no `mesh` entry, the loop runs on one device exactly
as it always has; num_devices > 1 (0 = all) replicates the state over a 1-D "data" mesh and
splits every batch's rows over it (`ptr_jax.parallel`), so phase batch sizes must be multiples
of the device count. The step computes what one device computes on the same global batch (to
float rounding). Checkpoints hold the state whole, so a run resumes under any device count.
On several hosts (mesh.multi_host; the launcher calls `parallel.initialize_distributed`), `data`
holds this host's share (`experiment_data` splits it by whole episodes) and each host draws its
part of every global batch (`parallel.host_mixer`: exactly floor(B * tau) prior rows over all
hosts); every checkpoint holds every host's sampler positions, so a multi-host run resumed on
as many hosts continues exactly, and one resumed on another number of hosts (or written by one
host and resumed on several) restarts each host's data stream.

Seeds. `train_seeds` (and `run_seeds`) train several runs that differ only in config.seed as
one update vmapped over the seeds, each with its own workdir, samplers, checkpoints and writer;
they match separate `train` runs to float rounding and resume exactly.

This module imports no TensorFlow: data held in memory (`InMemoryDataset`) trains without it.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.util
import logging
import os
import time
from typing import Callable, Iterable, Mapping, Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import tqdm
from jax.sharding import Mesh

from ptr_jax import checkpoints, metrics_writer, parallel
from ptr_jax.agents import get_agent
from ptr_jax.agents.common import AgentState, stack_trees
from ptr_jax.data import npz as data_npz
from ptr_jax.data import plan as data_plan
from ptr_jax.data.labels import TransitionConfig
from ptr_jax.data.memory import InMemoryDataset, InMemorySampler
from ptr_jax.data.mixing import BatchMixer, MixingSchedule, TransitionSampler
from ptr_jax.data.vocab import TaskVocabulary
from ptr_jax.metrics_writer import MetricsWriter

PHASES = ("pretrain", "finetune")
# Phase-config keys a resumed run may change (they do not change what any step computes).
RESUMABLE_KEYS = ("num_steps", "log_every", "checkpoint_every", "max_to_keep")
_SAMPLER_STREAMS = {"prior": 0, "target": 1}
BRIDGE_STORED_IMAGE_SIZE = 256  # frames in bridge RLDS files are 256x256 JPEGs


class NonFiniteMetricsError(FloatingPointError):
  """A metric became NaN or Inf; the message names it, its first step and the kept checkpoint."""


def fingerprint_dataset(dataset: InMemoryDataset) -> str:
  """sha256 (hex, 16 digits) of what the learner reads from a dataset.

  Covers episode keys and lengths, the vocabulary, every labelled array except the frames, and
  the first frame of each episode (hashing all frames of a large dataset would take seconds).
  """
  digest = hashlib.sha256()
  digest.update("\n".join(dataset.episode_keys).encode())
  digest.update("\n".join(dataset.vocab.names).encode())
  for array in (dataset.episode_starts, dataset.states, dataset.actions, dataset.rewards,
                dataset.masks, dataset.next_rows, dataset.task_ids,
                dataset.images[dataset.episode_starts[:-1]]):
    digest.update(np.ascontiguousarray(array).tobytes())
  return digest.hexdigest()[:16]


def with_vocabulary(dataset: InMemoryDataset, vocab: TaskVocabulary) -> InMemoryDataset:
  """The dataset with its task ids mapped into `vocab` by task name (ValueError for a task that
  `vocab` lacks)."""
  if dataset.vocab == vocab:
    return dataset
  used = np.unique(dataset.task_ids)
  mapping = np.full(dataset.vocab.size, -1, np.int32)
  mapping[used] = vocab.ids(dataset.vocab.names[i] for i in used)
  return dataclasses.replace(dataset, task_ids=mapping[dataset.task_ids].astype(np.int32),
                             vocab=vocab)


def dataset_tasks(dataset: InMemoryDataset | None) -> list[str]:
  """The task names that occur in a dataset (none for None)."""
  if dataset is None:
    return []
  return [dataset.vocab.names[task_id] for task_id in np.unique(dataset.task_ids)]


def joint_vocabulary(prior_tasks: Iterable[str], target_tasks: Iterable[str], *,
                     num_placeholders: int = 0,
                     aliases: Mapping[str, str] | None = None) -> TaskVocabulary:
  """The vocabulary of a PTR experiment: the prior tasks (sorted), `num_placeholders` reserved
  slots, then each target task that is not a prior task: aliased onto an existing task if listed
  in `aliases` (target task -> existing task), else bound to the next free reserved slot."""
  vocab = TaskVocabulary.build(prior_tasks, num_placeholders=num_placeholders)
  for task in sorted(set(target_tasks)):
    if task in vocab:
      continue
    if aliases and task in aliases:
      vocab = vocab.with_alias(task, aliases[task])
    else:
      vocab = vocab.bind_placeholder(task)
  return vocab


def fingerprint_source(source) -> str:
  """The fingerprint of a sampler: its dataset's (InMemorySampler), or for a streaming
  RldsTransitionSource the sha256 of its selected episode keys and transition config."""
  if isinstance(source, InMemorySampler):
    return fingerprint_dataset(source.dataset)
  records = getattr(source, "records", None)
  if records is None:
    raise TypeError(f"cannot fingerprint a {type(source).__name__}: expected an InMemorySampler "
                    "or an RldsTransitionSource")
  return _fingerprint_records(records, source.config)


def _fingerprint_records(records, transitions: TransitionConfig) -> str:
  digest = hashlib.sha256("\n".join(record.key for record in records).encode())
  digest.update(repr(transitions).encode())
  return digest.hexdigest()[:16]


def seeded_sampler(dataset: InMemoryDataset, vocab: TaskVocabulary, *, seed: int,
                   role: str, host: int | None = None) -> InMemorySampler:
  """A sampler over `dataset` (task ids mapped into `vocab`) on the `role` stream of `seed`, so
  prior and target draws are independent; on several hosts also of `host` (the process index),
  so that the hosts' row draws are independent too."""
  entropy = [seed, _SAMPLER_STREAMS[role]] + ([] if host is None else [host])
  stream = np.random.SeedSequence(entropy).generate_state(1)[0]
  return with_vocabulary(dataset, vocab).sampler(int(stream))


@dataclasses.dataclass(frozen=True)
class TrainData:
  """What the loop draws from: prior and target samplers (either may be None when the schedule
  never asks for it), their shared vocabulary and transition config, and a fingerprint per
  source ({"prior": ..., "target": ...}) that a resumed run must reproduce."""

  prior: TransitionSampler | None
  target: TransitionSampler | None
  vocab: TaskVocabulary
  transitions: TransitionConfig
  fingerprint: Mapping[str, str]

  @classmethod
  def from_datasets(cls, prior: InMemoryDataset | None, target: InMemoryDataset | None, *,
                    seed: int, vocab: TaskVocabulary | None = None) -> "TrainData":
    """Samplers over in-memory datasets (TF-free), each with its own seed stream of `seed`.

    vocab: the experiment vocabulary (default: `joint_vocabulary` of the two datasets without
      reserved slots); both datasets' task ids are mapped into it by name.
    """
    datasets = {"prior": prior, "target": target}
    present = {role: dataset for role, dataset in datasets.items() if dataset is not None}
    if not present:
      raise ValueError("TrainData.from_datasets: neither prior nor target data was given")
    configs = {dataset.config for dataset in present.values()}
    if len(configs) > 1:
      raise ValueError(f"TrainData.from_datasets: prior and target were labelled with different "
                       f"TransitionConfigs: {configs}")
    vocab = vocab or joint_vocabulary(dataset_tasks(prior), dataset_tasks(target))
    samplers = {role: seeded_sampler(dataset, vocab, seed=seed, role=role)
                for role, dataset in present.items()}
    return cls.from_sources(samplers.get("prior"), samplers.get("target"), vocab=vocab,
                            transitions=configs.pop())

  @classmethod
  def from_sources(cls, prior: TransitionSampler | None, target: TransitionSampler | None, *,
                   vocab: TaskVocabulary, transitions: TransitionConfig) -> "TrainData":
    """Any samplers (e.g. an RldsTransitionSource prior streaming bridge with tf.data, and an
    in-memory target), fingerprinted with `fingerprint_source`."""
    sources = {"prior": prior, "target": target}
    return cls(prior=prior, target=target, vocab=vocab, transitions=transitions,
               fingerprint={role: fingerprint_source(source)
                            for role, source in sources.items() if source is not None})


@dataclasses.dataclass
class TrainResult:
  """state: the final AgentState; step: its step; metrics: the last logged metrics (host
  floats); workdir: where the checkpoints are; train_seconds: the phase's wall time so far, over
  every invocation that resumed it (each adds its time up to its last checkpoint; runs trained
  together as seeds share one clock)."""

  state: AgentState
  step: int
  metrics: dict[str, float]
  workdir: str
  train_seconds: float = 0.0


_COMPILED_UPDATES: dict[tuple[str, str, Mesh | None, int], Callable] = {}


def compiled_update(agent_config, mesh: Mesh | None = None,
                    state: AgentState | None = None, num_seeds: int = 0) -> Callable:
  """jax.jit(agent.update) for `agent_config` with the state donated, built once per process,
  config, mesh and seed count (a notebook or test that trains twice compiles once).

  mesh: None for one device; else the step is `parallel.jit_update` on `mesh` (state replicated,
  batch rows split), and `state` (any state of this agent config) gives the state's structure.
  num_seeds > 0: the update vmapped over a leading seed axis of state and batch (one device).
  """
  key = (agent_config.kind, agent_config.to_json_best_effort(sort_keys=True), mesh, num_seeds)
  if key not in _COMPILED_UPDATES:
    update = functools.partial(get_agent(agent_config.kind).update, config=agent_config)
    if num_seeds:
      if mesh is not None:
        raise ValueError("compiled_update: seed-vmapped updates run on one device (mesh=None)")
      _COMPILED_UPDATES[key] = jax.jit(jax.vmap(update), donate_argnums=0)
    elif mesh is None:
      _COMPILED_UPDATES[key] = jax.jit(update, donate_argnums=0)
    elif state is None:
      raise ValueError("compiled_update: a mesh needs `state` for the state shardings")
    else:
      _COMPILED_UPDATES[key] = parallel.jit_update(update, mesh, state)
  return _COMPILED_UPDATES[key]


@functools.partial(jax.jit, donate_argnums=0)
def _track_nonfinite(first_bad_step: dict, metrics: dict, step: jax.Array) -> dict:
  """metric name -> the first step at which it was non-finite (-1: never), on device. step and
  the metrics may carry a leading seed axis (seed-vmapped runs share one step counter)."""
  step = jnp.max(step)
  return {name: jnp.where((first_bad < 0) & ~jnp.all(jnp.isfinite(metrics[name])), step,
                          first_bad)
          for name, first_bad in first_bad_step.items()}


def _raise_if_nonfinite(first_bad_step: dict, workdir: str) -> None:
  bad = {name: int(step) for name, step in jax.device_get(first_bad_step).items() if step >= 0}
  if not bad:
    return
  ordered = sorted(bad, key=lambda name: (bad[name], "loss" not in name, name))
  kept = checkpoints.latest_step(workdir)
  message = (f"training stopped: train/{ordered[0]} became non-finite (NaN or Inf) at step "
             f"{bad[ordered[0]]}")
  if len(ordered) > 1:
    message += "; also non-finite: " + ", ".join(f"train/{name} (step {bad[name]})"
                                                for name in ordered[1:])
  message += (f". The last good checkpoint is step {kept} in {checkpoints.checkpoint_dir(workdir)}"
              if kept is not None else ". No checkpoint was saved before that")
  raise NonFiniteMetricsError(message)


def _schedule(phase_config, init_step: int) -> MixingSchedule:
  if init_step:  # fine-tuning continues the step counter of pre-training
    return MixingSchedule.finetuning(tau=phase_config.tau, start_step=init_step)
  return MixingSchedule(tau=phase_config.tau)


def _resume_ignore(config, phase: str) -> list[str]:
  """Experiment-config keys a resumed run may change: every top-level entry except seed and this
  phase, and this phase's loop lengths. (The agent is compared on its own, with the fields added
  since the checkpoint at their defaults: `checkpoints.stored_agent_json`.)"""
  ignore = []
  for key in config.keys():
    if key not in ("seed", phase):
      ignore += [key, f"{key}."]
  return ignore + [f"{phase}.{key}" for key in RESUMABLE_KEYS]


def _metadata(config, phase: str, data: TrainData, init: dict | None) -> dict:
  transitions = data.transitions
  return {
      "agent_config": checkpoints.config_to_json(config.agent),
      "config": checkpoints.config_to_json(config),
      "phase": phase,
      "vocab": data.vocab.to_dict(),
      "action_bounds": checkpoints.action_bounds_to_json(transitions.action_bounds),
      "image_size": transitions.image_size,
      "transitions": {"camera": transitions.camera, "reward_steps": transitions.reward_steps,
                      "reward_scale": transitions.reward_scale,
                      "reward_shift": transitions.reward_shift},
      "dataset_fingerprint": dict(data.fingerprint),
      "init": init,
  }


def _initial_state(config, workdir: str, phase: str, data: TrainData, mixer_factory,
                   init_workdir: str | None, frozen_agent: AgentState | None,
                   mesh: Mesh | None):
  """(state, mixer, init, seconds) for a fresh or resumed run; init = {"workdir", "step"} of the
  checkpoint fine-tuning started from (None when pre-training); seconds = the wall time that the
  resumed checkpoint records for its phase (0 for a fresh one). The state is on the first local
  device, or replicated over `mesh` when one is given."""
  agent_config = config.agent

  def template():
    return checkpoints.abstract_state(agent_config, vocab_size=data.vocab.size,
                                      image_size=data.transitions.image_size)

  def restore(source_workdir: str, step: int):
    # Onto the mesh whatever device count wrote the checkpoint (orbax stores whole arrays).
    target = template()
    shardings = None if mesh is None else parallel.state_shardings(target, mesh)
    return checkpoints.restore(source_workdir, target, step=step, shardings=shardings)

  # Compatibility is checked on the metadata first: a mismatched config would otherwise fail
  # inside orbax with a shape error instead of naming the field.
  if checkpoints.latest_step(workdir) is not None:
    metadata = checkpoints.restore_metadata(workdir)
    if metadata.get("phase") != phase:
      raise ValueError(f"{workdir} holds a {metadata.get('phase')!r} run; this is a {phase!r} run "
                       "(use a separate workdir per phase)")
    checkpoints.check_compatible(
        metadata, agent_config, data.vocab, action_bounds=data.transitions.action_bounds,
        image_size=data.transitions.image_size, dataset_fingerprint=data.fingerprint,
        exact_vocab=True, experiment_config=config,
        experiment_ignore=_resume_ignore(config, phase))
    state, metadata, data_state = restore(workdir, metadata["step"])
    init = metadata["init"]
    mixer = mixer_factory(init["step"] if init else 0)
    host_state = parallel.host_data_state(data_state)
    if host_state is None:  # written by another number of hosts: only the step carries over
      mixer.step = int(metadata["step"])
    else:
      mixer.set_state(host_state)
    logging.info("resuming %s from step %d in %s", phase, metadata["step"], workdir)
    return state, mixer, init, float(metadata.get("train_seconds", 0.0))
  if phase == "finetune":
    if init_workdir is None:
      raise ValueError("phase 'finetune' needs init_workdir: the pre-training run to continue")
    metadata = checkpoints.restore_metadata(init_workdir)
    checkpoints.check_compatible(metadata, agent_config, data.vocab,
                                 action_bounds=data.transitions.action_bounds,
                                 image_size=data.transitions.image_size)
    state, metadata, _ = restore(init_workdir, metadata["step"])
    prior_fingerprint = (metadata.get("dataset_fingerprint") or {}).get("prior")
    if prior_fingerprint and prior_fingerprint != data.fingerprint.get("prior", prior_fingerprint):
      logging.warning("fine-tuning on prior data (%s) other than pre-training's (%s)",
                      data.fingerprint.get("prior"), prior_fingerprint)
    init = {"workdir": os.path.abspath(init_workdir), "step": int(metadata["step"])}
    mixer = mixer_factory(init["step"])
    mixer.step = init["step"]  # the schedule counts global steps: tau applies from here on
    logging.info("fine-tuning from step %d of %s", init["step"], init_workdir)
    return state, mixer, init, 0.0
  agent = get_agent(agent_config.kind)
  batch = checkpoints.example_batch(agent_config, vocab_size=data.vocab.size,
                                    image_size=data.transitions.image_size)
  rng = jax.random.key(config.seed)
  extra = (frozen_agent,) if agent_config.kind == "bc" and agent_config.awbc.enabled else ()
  state = agent.create(agent_config, rng, batch, *extra)
  if mesh is not None:
    return parallel.put_state(state, mesh), mixer_factory(0), None, 0.0
  # Committed to the device a restore places it on, so fresh and resumed runs share one
  # compiled update (jit keys its cache on whether arguments are committed).
  return jax.device_put(state, jax.local_devices()[0]), mixer_factory(0), None, 0.0


@dataclasses.dataclass
class SeedRun:
  """One run of `train_seeds`: the arguments `train` takes for one workdir."""

  config: ml_collections.ConfigDict
  workdir: str
  data: TrainData
  writer: MetricsWriter | None = None
  init_workdir: str | None = None
  frozen_agent: AgentState | None = None


def train(config, workdir: str, *, data: TrainData, phase: str = "pretrain",
          writer: MetricsWriter | None = None, init_workdir: str | None = None,
          frozen_agent: AgentState | None = None, progress: bool = True) -> TrainResult:
  """Runs (or resumes) one phase in `workdir`; returns the final state.

  data: the samplers; phase: "pretrain" or "finetune" (see the module docstring);
  writer: receives train/, data/ and timer/ metrics every `log_every` steps (None: not logged);
  init_workdir: the run fine-tuning continues (phase "finetune" only);
  frozen_agent: the fine-tuned PTR state whose critic weights AW-BC (config.agent.awbc).
  config.mesh (optional) selects the devices (see the module docstring); on several hosts `data`
  is this host's share and batch_size stays the global batch size.
  Raises NonFiniteMetricsError on NaN/Inf metrics and ValueError on an incompatible checkpoint
  or a batch size that the device count does not divide.
  """
  run = SeedRun(config, workdir, data, writer, init_workdir, frozen_agent)
  return train_seeds([run], phase=phase, progress=progress)[0]


def _seed(tree, index: int):
  return jax.tree.map(lambda leaf: leaf[index], tree)


def _check_seed_runs(runs: Sequence[SeedRun], phase: str) -> None:
  """Seed-vmapped runs must be one experiment but for config.seed, on one device."""
  reference = runs[0].config
  for run in runs[1:]:
    for key in ("agent", phase):
      if run.config[key].to_json_best_effort(sort_keys=True) != reference[key].to_json_best_effort(
          sort_keys=True):
        raise ValueError(f"train_seeds: the runs differ in config.{key}; only config.seed may "
                         f"differ ({run.workdir} vs {runs[0].workdir})")
  if len({run.config.seed for run in runs}) != len(runs):
    raise ValueError(f"train_seeds: two runs share a seed: {[run.config.seed for run in runs]}")
  if parallel.mesh_from_config(reference.get("mesh")) is not None:
    raise ValueError("train_seeds: several seeds run on one device; set config.mesh.num_devices=1")


def train_seeds(runs: Sequence[SeedRun], *, phase: str = "pretrain",
                progress: bool = True) -> list[TrainResult]:
  """`train` for several runs that differ only in config.seed (and so in parameters and data
  draws), as one jitted update vmapped over the seeds: many small kernels become fewer larger
  ones on an accelerator. Each run keeps its own workdir, samplers, checkpoints (one seed's
  state each, as `train` writes them) and writer, and resumes like `train`; all runs must be at
  the same step. A non-finite metric in any seed stops all of them (NonFiniteMetricsError, the
  last good checkpoints kept). One run is exactly `train`. Returns one TrainResult per run, in
  order.
  """
  if phase not in PHASES:
    raise ValueError(f"unknown phase {phase!r}; expected one of {PHASES}")
  if not runs:
    raise ValueError("train_seeds needs at least one run")
  vmapped = len(runs) > 1
  if vmapped:
    _check_seed_runs(runs, phase)
  config = runs[0].config
  phase_config = config[phase]
  for key in ("log_every", "checkpoint_every", "batch_size"):
    if phase_config[key] < 1:
      raise ValueError(f"config.{phase}.{key} must be >= 1, got {phase_config[key]}")
  mesh = parallel.mesh_from_config(config.get("mesh"))
  if mesh is not None and phase_config.batch_size % mesh.size:
    raise ValueError(f"config.{phase}.batch_size={phase_config.batch_size} is not divisible by "
                     f"the {mesh.size} devices of config.mesh (num_devices="
                     f"{config.mesh.get('num_devices', 1)}); use a multiple of {mesh.size}")

  def mixer_factory(data: TrainData):
    def make(init_step: int) -> BatchMixer:
      schedule = _schedule(phase_config, init_step)
      if jax.process_count() > 1:  # this host's rows of each global batch
        return parallel.host_mixer(data.prior, data.target, schedule, phase_config.batch_size,
                                   data.vocab)
      return BatchMixer(data.prior, data.target, schedule, phase_config.batch_size, data.vocab)
    return make

  clock_start = time.perf_counter()
  states, mixers, inits, seconds_before = zip(*[
      _initial_state(run.config, run.workdir, phase, run.data, mixer_factory(run.data),
                     run.init_workdir, run.frozen_agent, mesh) for run in runs])

  def train_seconds(index: int) -> float:  # the phase's wall time, earlier invocations included
    return seconds_before[index] + time.perf_counter() - clock_start

  start_steps = {int(jax.device_get(state.step)) for state in states}
  if len(start_steps) > 1:
    raise ValueError(f"train_seeds: the runs are at different steps {sorted(start_steps)}; "
                     "resume them one by one with train() first")
  start_step = start_steps.pop()
  end_step = (inits[0]["step"] if inits[0] else 0) + phase_config.num_steps
  metadata = [_metadata(run.config, phase, run.data, init) for run, init in zip(runs, inits)]
  state = stack_trees(states) if vmapped else states[0]
  update = compiled_update(config.agent, mesh, state, num_seeds=len(runs) if vmapped else 0)
  max_to_keep = phase_config.max_to_keep or None
  first_bad_step = None
  last_metrics: list[dict[str, float]] = [{} for _ in runs]
  interval_start, interval_steps, data_seconds = time.perf_counter(), 0, 0.0
  bar = tqdm.tqdm(total=end_step, initial=start_step, desc=phase, disable=not progress,
                  dynamic_ncols=True)
  try:
    for step in range(start_step + 1, end_step + 1):  # `step` = state.step after this update
      data_start = time.perf_counter()
      batches, data_metrics = zip(*(mixer.next() for mixer in mixers))
      batch = stack_trees(batches, np) if vmapped else batches[0]
      batch = jax.device_put(batch) if mesh is None else parallel.shard_batch(batch, mesh)
      data_seconds += time.perf_counter() - data_start
      with jax.transfer_guard("disallow"):  # no hidden host<->device copies in the hot loop
        state, metrics = update(state, batch)
        if first_bad_step is None:
          first_bad_step = jax.device_put({name: np.int32(-1) for name in metrics},
                                          None if mesh is None else parallel.replicated(mesh))
        first_bad_step = _track_nonfinite(first_bad_step, metrics, state.step)
      interval_steps += 1
      bar.update(1)
      log_now = step % phase_config.log_every == 0 or step == end_step
      save_now = step % phase_config.checkpoint_every == 0 or step == end_step
      if log_now or save_now:
        _raise_if_nonfinite(first_bad_step, runs[0].workdir)
      if log_now:
        host_metrics = jax.device_get(metrics)
        elapsed = time.perf_counter() - interval_start  # after the sync: device time included
        timers = {"timer/steps_per_second": interval_steps / elapsed,
                  "timer/data_seconds_per_step": data_seconds / interval_steps,
                  "timer/data_fraction": data_seconds / elapsed}
        for index, run in enumerate(runs):
          values = {f"train/{name}": float(value[index] if vmapped else value)
                    for name, value in host_metrics.items()}
          values.update(data_metrics[index])
          values.update(timers)
          last_metrics[index] = values
          if run.writer is not None:
            run.writer.write(step, values)
        bar.set_postfix({name.split("/")[-1]: f"{value:.3g}"
                         for name, value in last_metrics[0].items()
                         if name in ("train/critic_loss", "train/bc_loss", "train/q_data")})
        interval_start, interval_steps, data_seconds = time.perf_counter(), 0, 0.0
      if save_now:
        for index, run in enumerate(runs):
          checkpoints.save(run.workdir, _seed(state, index) if vmapped else state, step=step,
                           metadata={**metadata[index], "train_seconds": train_seconds(index)},
                           data_state=parallel.checkpoint_data_state(mixers[index].get_state()),
                           max_to_keep=max_to_keep)
  finally:
    bar.close()
  return [TrainResult(state=_seed(state, index) if vmapped else state,
                      step=max(start_step, end_step), metrics=last_metrics[index],
                      workdir=run.workdir, train_seconds=train_seconds(index))
          for index, run in enumerate(runs)]


def _transition_config(data_config) -> TransitionConfig:
  """The action bounds data.action_normalization chooses (`data_plan.action_bounds`: the
  dataset's percentiles, or data.action_low / data.action_high, default the WidowX bounds) map
  the actions to [-1, 1]; checkpoints store them, and the policy maps its actions back."""
  bounds = data_plan.action_bounds(data_config)
  return TransitionConfig(camera=data_config.camera, image_size=data_config.image_size,
                          reward_steps=data_config.reward_steps,
                          reward_scale=data_config.reward_scale,
                          reward_shift=data_config.reward_shift, action_bounds=bounds)


def load_datasets(data_config, *, include_prior: bool = True
                  ) -> tuple[InMemoryDataset | None, InMemoryDataset | None,
                             InMemoryDataset | None]:
  """(prior, target, heldout) in-memory datasets as an experiment's `data` config describes.

  data_config fields: format ("npz": files written by `launch.generate_data --format=npz`,
  TF-free; "rlds": bridge-layout TFDS datasets, needs TensorFlow), prior_path / target_path
  (npz: file; rlds: "<data_dir>/<name>"), optional heldout_path, heldout_fraction (held-out
  target episodes for checkpoint selection when there is no heldout_path), split_seed,
  image_size, camera, reward_steps, reward_scale, reward_shift, and for rlds optional
  stored_image_size (default 256, bridge's) and prior_filter / target_filter dicts of
  `EpisodeFilter` fields (e.g. exclude_scenes). Unset
  paths (and the prior when not include_prior) give None. rlds configs are checked first
  (`data_plan.check`: a filter selecting nothing, episodes in two roles, invalid datasets).
  """
  if data_config.format == "rlds":
    data_plan.check(data_config)
  transitions = _transition_config(data_config)

  def load(path: str | None, role: str) -> InMemoryDataset | None:
    if not path:
      return None
    if not os.path.exists(path):
      hint = ("`python -m launch.generate_data` writes the simulated datasets (README, 'Training, "
              "selection and evaluation'), and the sim configs read them from --config.data_dir"
              if data_config.format == "npz" else
              "data.prior_path / target_path name bridge-layout RLDS datasets "
              "'<tfds data_dir>/<name>' (README, 'Data')")
      raise FileNotFoundError(f"dataset {path!r} does not exist: {hint}")
    if data_config.format == "npz":
      from envs.generation import load_episodes  # pylint: disable=import-outside-toplevel
      return InMemoryDataset.from_episodes(data_npz.load_checked(path, load_episodes),
                                           config=transitions)
    if data_config.format == "rlds":
      data_dir, name = os.path.split(os.path.normpath(path))
      return InMemoryDataset.from_rlds(
          data_dir, name, config=transitions,
          episode_filter=data_plan.episode_filter(data_config, role),
          stored_image_size=data_config.get("stored_image_size", BRIDGE_STORED_IMAGE_SIZE))
    raise ValueError(f"data.format must be 'npz' or 'rlds', got {data_config.format!r}")

  prior = load(data_config.prior_path, "prior") if include_prior else None
  target = load(data_config.target_path, "target")
  heldout = load(data_config.get("heldout_path"), "target")
  if target is not None and heldout is None and data_config.heldout_fraction > 0:
    target, heldout = target.split(data_config.heldout_fraction, data_config.split_seed)
  return prior, target, heldout


def _prior_stream(config, transitions: TransitionConfig):
  """(index, selected records) of the RLDS prior that data.stream_prior reads with tf.data."""
  from ptr_jax.data import index as index_lib  # pylint: disable=import-outside-toplevel
  data_config = config.data
  if data_config.format != "rlds":
    raise ValueError("data.stream_prior needs data.format='rlds'")
  data_dir, name = os.path.split(os.path.normpath(data_config.prior_path))
  index = index_lib.load_index(
      data_dir, name, action_bounds=transitions.action_bounds, num_threads=data_config.num_threads,
      image_size=data_config.get("stored_image_size", BRIDGE_STORED_IMAGE_SIZE))
  return index, index_lib.select_episodes(index.records,
                                          data_plan.episode_filter(data_config, "prior"))


def experiment_data(config, phase: str = "pretrain", *, loaded: dict | None = None
                    ) -> tuple[TrainData, InMemoryDataset | None]:
  """(TrainData, held-out target episodes) for an experiment config, vocabulary included.

  With data.stream_prior (rlds only), the prior is streamed by tf.data (`RldsTransitionSource`,
  batches of the phase's prior rows floor(B * tau)) instead of held in memory: bridge at 128x128
  would take ~100 GiB of RAM. Its resumed stream is a fresh shuffle, not the exact
  continuation (see RldsTransitionSource).

  On several hosts (jax.process_count() > 1) the samplers draw from this host's whole episodes
  only (`parallel.process_share`, `parallel.host_share`; the streamed prior reads only this
  host's records), while the fingerprint stays the whole data's, the same on every host.

  loaded: a dict that keeps the datasets read for each data config, so that the seeds of one
  experiment (`run_seeds`) read them once; every call still builds samplers of its own seed.
  """
  data_config = config.data
  stream = bool(data_config.get("stream_prior")) and bool(data_config.prior_path)
  loaded = {} if loaded is None else loaded
  key = (data_config.to_json_best_effort(sort_keys=True), stream)
  if key not in loaded:
    loaded[key] = load_datasets(data_config, include_prior=not stream)
  prior, target, heldout = loaded[key]
  transitions = _transition_config(data_config)
  if stream:
    index, records = _prior_stream(config, transitions)
    prior_tasks = sorted({record.task for record in records})
  else:
    prior_tasks = dataset_tasks(prior)
  vocab = joint_vocabulary(prior_tasks, dataset_tasks(target),
                           num_placeholders=data_config.num_placeholders,
                           aliases=dict(data_config.target_aliases))
  heldout = with_vocabulary(heldout, vocab) if heldout is not None else None
  multi_host = jax.process_count() > 1
  if not stream:
    data = TrainData.from_datasets(prior, target, seed=config.seed, vocab=vocab)
    if multi_host:
      data = dataclasses.replace(data, **{
          role: seeded_sampler(parallel.process_share(dataset), vocab, seed=config.seed,
                               role=role, host=jax.process_index())
          for role, dataset in (("prior", prior), ("target", target)) if dataset is not None})
    return data, heldout
  from ptr_jax.data import pipeline  # pylint: disable=import-outside-toplevel
  phase_config = config[phase]
  prior_rows = MixingSchedule(tau=phase_config.tau).prior_count(0, phase_config.batch_size)
  # Of the whole data (what from_sources computes on one host), before the host split.
  fingerprint = {"prior": _fingerprint_records(records, transitions)}
  if target is not None:
    target = with_vocabulary(target, vocab)
    fingerprint["target"] = fingerprint_dataset(target)
  stream_seed = config.seed
  if multi_host:
    records = parallel.host_share(records, [record.length for record in records])
    prior_rows = parallel.share_of(prior_rows, jax.process_index(), jax.process_count())
    # Each host shuffles on a stream of its own, as its in-memory samplers draw (seeded_sampler).
    stream_seed = int(
        np.random.SeedSequence([config.seed, jax.process_index()]).generate_state(1)[0])
  source = pipeline.RldsTransitionSource(
      index, records, vocab, transitions, pipeline.PipelineConfig(
          batch_size=max(1, prior_rows), shuffle_buffer=data_config.shuffle_buffer,
          num_threads=data_config.num_threads, ram_budget_gb=data_config.ram_budget_gb,
          seed=stream_seed))
  target_sampler = None
  if target is not None:
    target_sampler = seeded_sampler(parallel.process_share(target) if multi_host else target,
                                    vocab, seed=config.seed, role="target",
                                    host=jax.process_index() if multi_host else None)
  return TrainData(prior=source, target=target_sampler, vocab=vocab, transitions=transitions,
                   fingerprint=fingerprint), heldout


def _awbc_frozen_agent(config, data: TrainData) -> AgentState:
  """The fine-tuned PTR state whose critic weights AW-BC, from config.awbc_workdir (a phase
  workdir such as <ptr run>/finetune), checked against config.agent.awbc.agent."""
  frozen_workdir = config.get("awbc_workdir")
  if not frozen_workdir:
    raise ValueError("AW-BC (agent.awbc.enabled) needs config.awbc_workdir: the fine-tuning "
                     "workdir of a PTR run, e.g. <ptr workdir>/finetune")
  frozen_agent, metadata, _ = checkpoints.restore(frozen_workdir)
  checkpoints.check_compatible(metadata, config.agent.awbc.agent, data.vocab,
                               action_bounds=data.transitions.action_bounds,
                               image_size=data.transitions.image_size)
  return frozen_agent


def phase_workdir(workdir: str, phase: str) -> str:
  """An experiment's workdir holds one subdirectory per phase: <workdir>/<phase>."""
  return os.path.join(workdir, phase)


def last_phase_workdir(workdir: str) -> str:
  """The phase that selection and evaluation read: <workdir>/finetune when it holds
  checkpoints, else <workdir>/pretrain (single-phase methods)."""
  finetune = phase_workdir(workdir, "finetune")
  return finetune if checkpoints.all_steps(finetune) else phase_workdir(workdir, "pretrain")


def run(config, workdir: str, phase: str, *, writer: MetricsWriter | None = None,
        progress: bool = True) -> TrainResult:
  """What `launch.pretrain` / `launch.finetune` call: load the data the config names, build the
  writer (JSONL + TensorBoard, wandb if config.log.wandb_project), train the phase in
  <workdir>/<phase> (fine-tuning continues <workdir>/pretrain unless
  config.finetune.init_workdir names another run)."""
  return run_seeds([config], [workdir], phase, writers=[writer], progress=progress)[0]


def run_seeds(configs: Sequence, workdirs: Sequence[str], phase: str, *,
              writers: Sequence[MetricsWriter | None] | None = None,
              progress: bool = True) -> list[TrainResult]:
  """`run` for several seeds of one experiment (configs differing only in seed, one workdir
  each), trained together by `train_seeds` (one seed-vmapped update). The datasets are read
  once; each seed draws from samplers of its own."""
  writers = list(writers) if writers is not None else [None] * len(configs)
  runs, own_writers, loaded = [], [], {}
  for config, workdir, writer in zip(configs, workdirs, writers):
    if phase == "finetune" and not config.finetune.enabled:
      raise ValueError(f"method {config.get('method')!r} has no fine-tuning phase "
                       "(config.finetune.enabled is False)")
    tau = config[phase].tau
    for role, needed in (("prior", tau > 0), ("target", tau < 1)):
      if needed and not config.data[f"{role}_path"]:
        raise ValueError(f"config.data.{role}_path is required: phase {phase!r} draws {role} "
                         f"data (tau={tau}); set it with --config.data.{role}_path=...")
    data, _ = experiment_data(config, phase, loaded=loaded)
    run_dir = phase_workdir(workdir, phase)
    init_workdir = None
    if phase == "finetune":
      init_workdir = config.finetune.get("init_workdir") or phase_workdir(workdir, "pretrain")
    frozen_agent = None
    if config.agent.kind == "bc" and config.agent.awbc.enabled:
      frozen_agent = _awbc_frozen_agent(config, data)
    if writer is None:
      writer = metrics_writer.make_writer(run_dir, wandb_project=config.log.wandb_project,
                                          wandb_name=config.log.get("wandb_name") or None,
                                          wandb_config=checkpoints.config_to_json(config))
      own_writers.append(writer)
    runs.append(SeedRun(config, run_dir, data, writer, init_workdir, frozen_agent))
  try:
    return train_seeds(runs, phase=phase, progress=progress)
  finally:
    for writer in own_writers:
      writer.close()


def hide_gpus_from_tensorflow() -> None:
  """Launchers call this first: if TensorFlow is installed, it must not take GPU memory (only
  the tf.data input pipeline uses it, on the CPU)."""
  if importlib.util.find_spec("tensorflow") is None:
    return
  import tensorflow as tf  # pylint: disable=import-outside-toplevel
  tf.config.set_visible_devices([], "GPU")
