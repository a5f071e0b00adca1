"""What the training loop draws from: samplers over the prior and target data of an experiment,
their task vocabulary, and the fingerprints a resumed run must reproduce.

    data, heldout = training_data.experiment_data(config)            # what the config names
    data = training_data.TrainData.from_datasets(prior, target, seed=0)  # in-memory datasets

Datasets are either npz files of episodes (`launch.generate_data --format=npz`, TF-free) or
bridge-layout RLDS datasets (TensorFlow). Each role (prior, target) draws from its own seed stream
of config.seed, and on several hosts also of the process index, so that no two draws repeat. On
several hosts each host's samplers hold its own whole episodes (`host_shares`), while the
fingerprint stays the whole data's, the same on every host.

This module imports no TensorFlow: data held in memory (`InMemoryDataset`) trains without it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from typing import Iterable, Mapping

import jax
import numpy as np

from ptr_jax import checkpoints, compatibility, host_shares
from ptr_jax.agents import configs as agent_configs
from ptr_jax.agents.common import AgentState
from ptr_jax.data import npz as data_npz
from ptr_jax.data import plan as data_plan
from ptr_jax.data.filters import select_episodes
from ptr_jax.data.labels import TransitionConfig
from ptr_jax.data.memory import InMemoryDataset, InMemorySampler
from ptr_jax.data.metadata import is_simulated
from ptr_jax.data.mixing import MixingSchedule, TransitionSampler
from ptr_jax.data.vocab import TaskVocabulary

_SAMPLER_STREAMS = {"prior": 0, "target": 1}
BRIDGE_STORED_IMAGE_SIZE = 256  # frames in bridge RLDS files are 256x256 JPEGs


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


def host_data(prior: InMemoryDataset | None, target: InMemoryDataset | None, *, seed: int,
              vocab: TaskVocabulary | None = None) -> TrainData:
  """`TrainData.from_datasets` of this host: on several hosts (jax.process_count() > 1) its
  samplers draw from this host's whole episodes only (`host_shares.process_share`), each on a
  stream of its own, while the fingerprint stays the whole data's, the same on every host."""
  data = TrainData.from_datasets(prior, target, seed=seed, vocab=vocab)
  if jax.process_count() == 1:
    return data
  return dataclasses.replace(data, **{
      role: seeded_sampler(host_shares.process_share(dataset), data.vocab, seed=seed, role=role,
                           host=jax.process_index())
      for role, dataset in (("prior", prior), ("target", target)) if dataset is not None})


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
      dataset = InMemoryDataset.from_rlds(
          data_dir, name, config=transitions,
          episode_filter=data_plan.episode_filter(data_config, role),
          stored_image_size=data_config.get("stored_image_size", BRIDGE_STORED_IMAGE_SIZE))
      check_scene_versions([key.rsplit("#", 1)[0] for key in dataset.episode_keys], path)
      return dataset
    raise ValueError(f"data.format must be 'npz' or 'rlds', got {data_config.format!r}")

  prior = load(data_config.prior_path, "prior") if include_prior else None
  target = load(data_config.target_path, "target")
  heldout = load(data_config.get("heldout_path"), "target")
  if target is not None and heldout is None and data_config.heldout_fraction > 0:
    target, heldout = target.split(data_config.heldout_fraction, data_config.split_seed)
  return prior, target, heldout


def check_scene_versions(file_paths: list[str], source: str) -> None:
  """Refuses simulated episodes (RLDS written by `launch.generate_data --format=rlds`) of a scene
  version other than the simulator's, as the npz loader does; bridge episodes pass, and only
  simulated data import the simulator."""
  if any(is_simulated(file_path) for file_path in file_paths):
    from envs import generation  # pylint: disable=import-outside-toplevel
    generation.check_scene_versions(file_paths, source)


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
  records = select_episodes(index.records, data_plan.episode_filter(data_config, "prior"))
  check_scene_versions([record.file_path for record in records], data_config.prior_path)
  return index, records


def experiment_data(config, phase: str = "pretrain", *, loaded: dict | None = None
                    ) -> tuple[TrainData, InMemoryDataset | None]:
  """(TrainData, held-out target episodes) for an experiment config, vocabulary included.

  With data.stream_prior (rlds only), the prior is streamed by tf.data (`RldsTransitionSource`,
  batches of the phase's prior rows floor(B * tau)) instead of held in memory: bridge at 128x128
  would take ~100 GiB of RAM. Its resumed stream is a fresh shuffle, not the exact
  continuation (see RldsTransitionSource).

  On several hosts (jax.process_count() > 1) the samplers draw from this host's whole episodes
  only (`host_shares.process_share`, `host_shares.host_share`; the streamed prior reads only this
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
    return host_data(prior, target, seed=config.seed, vocab=vocab), heldout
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
    records = host_shares.host_share(records, [record.length for record in records])
    prior_rows = host_shares.share_of(prior_rows, jax.process_index(), jax.process_count())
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
    target_sampler = seeded_sampler(host_shares.process_share(target) if multi_host else target,
                                    vocab, seed=config.seed, role="target",
                                    host=jax.process_index() if multi_host else None)
  return TrainData(prior=source, target=target_sampler, vocab=vocab, transitions=transitions,
                   fingerprint=fingerprint), heldout


def frozen_awbc_agent(config, data: TrainData) -> AgentState:
  """The fine-tuned PTR state whose critic weights AW-BC, from config.awbc_workdir (a phase
  workdir such as <ptr run>/finetune), checked against config.agent.awbc.agent."""
  frozen_workdir = config.get("awbc_workdir")
  if not frozen_workdir:
    raise ValueError("AW-BC (agent.awbc.enabled) needs config.awbc_workdir: the fine-tuning "
                     "workdir of a PTR run, e.g. <ptr workdir>/finetune")
  frozen_agent, metadata, _ = checkpoints.restore(frozen_workdir)
  metadata = {**metadata,
              "agent_config": agent_configs.without_removed_options(metadata["agent_config"])}
  compatibility.check_compatible(metadata, config.agent.awbc.agent, data.vocab,
                               action_bounds=data.transitions.action_bounds,
                               image_size=data.transitions.image_size)
  return frozen_agent
