"""The tf.data pipeline from an RLDS dataset in the bridge layout to numpy `Batch`es.

Per element, in order:
  1. episodes are read with every camera still JPEG-encoded and filtered by their key
     ("file_path#episode_id") against the episodes selected from the metadata index, before any
     step is parsed or any frame decoded;
  2. each surviving episode's steps become tensors and are labelled by `labels.label_episode`
     (the same numpy code as the in-memory path, through tf.numpy_function, once per episode;
     an episode with no is_last step is labelled as truncated);
     o_t and o_t+1 are paired within the episode as two JPEG strings;
  3. transitions are shuffled while their frames are still encoded (a 256x256 bridge JPEG is
     ~10-20 KB, the decoded 128x128 pair 96 KiB), then decoded and resized in one map;
  4. batches of `batch_size` are prefetched; task ids become one-hot rows in numpy (`vocab`).
Thread counts and the RAM budget are explicit (`PipelineConfig`); TensorFlow never sees a GPU.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Sequence

import numpy as np

from ptr_jax.data import rlds_io
from ptr_jax.data.episode import Episode
from ptr_jax.data.filters import EpisodeFilter, select_episodes
from ptr_jax.data.index import DatasetIndex, EpisodeRecord, load_index
from ptr_jax.data.labels import TransitionConfig, label_episode
from ptr_jax.data.vocab import TaskVocabulary
from ptr_jax.types import Batch


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
  """Resources and randomness of the tf.data pipeline.

  batch_size: transitions per yielded batch (for a mixer, the prior slice floor(B * tau)).
  shuffle_buffer: transitions held, JPEG-encoded, in the shuffle buffer.
  num_threads: threads for file reads, episode parsing and JPEG decoding (tf.data's private
    thread pool; one op thread each).
  ram_budget_gb: RAM budget in GiB: tf.data autotuning's cap on its prefetch and parallelism
    buffers; a warning is logged when the shuffle buffer could exceed it on its own.
  deterministic: fixed file order and deterministic parallel maps (tests, exact comparisons).
  seed: seeds file shuffling and the transition shuffle.
  prefetch_batches: decoded batches kept ready.
  """

  batch_size: int = 256
  shuffle_buffer: int = 20_000
  num_threads: int = 2
  ram_budget_gb: float = 4.0
  deterministic: bool = False
  seed: int = 0
  prefetch_batches: int = 2

  def __post_init__(self):
    for field in ("batch_size", "shuffle_buffer", "num_threads", "prefetch_batches"):
      if getattr(self, field) < 1:
        raise ValueError(f"PipelineConfig: {field} must be >= 1, got {getattr(self, field)}")
    if self.ram_budget_gb <= 0:
      raise ValueError(f"PipelineConfig: ram_budget_gb must be positive, got {self.ram_budget_gb}")


def selected_episodes(builder, records: Sequence[EpisodeRecord], values: Sequence[int], *,
                      num_threads: int, deterministic: bool, seed: int):
  """tf.data.Dataset of (episode, value) for the episodes in `records`, value = values[i] >= 0.

  The filter reads only the episode metadata: frames are never decoded for other episodes.
  """
  tf, _ = rlds_io.import_tf()
  if not records:
    raise ValueError("no episodes selected: check the episode filter against the index "
                     "(launch.validate_data lists the scenes and tasks)")
  table = tf.lookup.StaticHashTable(
      tf.lookup.KeyValueTensorInitializer(
          tf.constant([record.key for record in records]),
          tf.constant(np.asarray(values, np.int64))), default_value=-1)
  splits = sorted({record.split for record in records})
  episodes = rlds_io.episode_dataset(builder, splits, num_threads=num_threads,
                                     deterministic=deterministic, seed=seed)
  episodes = episodes.map(
      lambda episode: (episode, table.lookup(rlds_io.episode_key(tf, episode["episode_metadata"]))))
  return episodes.filter(lambda episode, value: value >= 0)


def transition_dataset(index: DatasetIndex, records: Sequence[EpisodeRecord],
                       vocab: TaskVocabulary, config: TransitionConfig, pipeline: PipelineConfig):
  """An endless tf.data.Dataset of dict batches (numpy-convertible) of labelled transitions.

  Keys: images/next_images (B, S, S, 3) uint8, states/next_states (B, 7) float32, actions
  (B, A) float32 in [-1, 1], rewards/masks (B,) float32, task_ids (B,) int64.
  """
  tf, _ = rlds_io.import_tf()
  builder = rlds_io.open_builder(index.builder_dir)
  episodes = selected_episodes(builder, records, vocab.ids(record.task for record in records),
                               num_threads=pipeline.num_threads,
                               deterministic=pipeline.deterministic, seed=pipeline.seed)

  def label(raw_actions, truncated):
    labels = label_episode(raw_actions, config, truncated=bool(truncated))
    return labels.actions, labels.rewards, labels.masks, labels.next_steps

  def to_transitions(episode, task_id):
    steps = rlds_io.batch_steps(tf, episode["steps"])
    jpegs = steps["observation"][config.camera]
    states = steps["observation"]["state"]
    truncated = tf.logical_not(tf.reduce_any(steps["is_last"]))  # as validate.is_truncated
    actions, rewards, masks, next_steps = tf.numpy_function(
        label, [steps["action"], truncated], [tf.float32, tf.float32, tf.float32, tf.int64],
        stateful=False)
    length = tf.shape(jpegs)[0]
    return {
        "jpeg": jpegs, "next_jpeg": tf.gather(jpegs, next_steps),
        "states": states, "next_states": tf.gather(states, next_steps),
        "actions": tf.ensure_shape(actions, [None, config.action_bounds.dims]),
        "rewards": tf.ensure_shape(rewards, [None]), "masks": tf.ensure_shape(masks, [None]),
        "task_ids": tf.fill([length], task_id),
    }

  def decode(transition):
    transition = dict(transition)
    transition["images"] = rlds_io.decode_and_resize(tf, transition.pop("jpeg"), config.image_size)
    transition["next_images"] = rlds_io.decode_and_resize(tf, transition.pop("next_jpeg"),
                                                          config.image_size)
    return transition

  threads = pipeline.num_threads
  transitions = (episodes.repeat()
                 .map(to_transitions, num_parallel_calls=threads)
                 .unbatch()
                 .shuffle(pipeline.shuffle_buffer, seed=pipeline.seed)
                 .map(decode, num_parallel_calls=threads)
                 .batch(pipeline.batch_size, drop_remainder=True)
                 .prefetch(pipeline.prefetch_batches))
  options = tf.data.Options()
  options.deterministic = pipeline.deterministic
  options.threading.private_threadpool_size = threads
  options.threading.max_intra_op_parallelism = 1
  options.autotune.ram_budget = int(pipeline.ram_budget_gb * 2**30)
  return transitions.with_options(options)


class RldsTransitionSource:
  """Numpy `Batch`es of any size from the tf.data pipeline (a prior source for `BatchMixer`).

  `sample(count)` hands out rows of the pipeline's batches in order, returning a pipeline batch
  without copying when count equals PipelineConfig.batch_size. Resuming: the state is plain JSON
  (seed, number of restarts, rows drawn); `set_state` rebuilds the pipeline with a seed derived
  from (seed, restarts), so a resumed run is deterministic given its checkpoint. tf.data keeps
  no cheap exportable iterator position (the shuffle buffer alone is gigabytes), so the resumed
  stream is a fresh shuffle rather than the continuation of the interrupted one; the in-memory
  sampler resumes exactly.
  """

  def __init__(self, index: DatasetIndex, records: Sequence[EpisodeRecord],
               vocab: TaskVocabulary, config: TransitionConfig, pipeline: PipelineConfig):
    self.index, self.records, self.vocab = index, list(records), vocab
    self.config, self.pipeline = config, pipeline
    self._restarts = 0
    self._rows_drawn = 0
    self._start()

  @classmethod
  def from_directory(cls, data_dir: str, name: str, *, vocab: TaskVocabulary,
                     config: TransitionConfig = TransitionConfig(),
                     pipeline: PipelineConfig = PipelineConfig(),
                     episode_filter: EpisodeFilter = EpisodeFilter(), version: str | None = None,
                     stored_image_size: int = 256,
                     index_path: str | None = None) -> "RldsTransitionSource":
    """Validate and index data_dir/name (DataValidationError on problems), select, and stream."""
    index = load_index(data_dir, name, version=version, image_size=stored_image_size,
                       index_path=index_path, num_threads=pipeline.num_threads)
    return cls(index, select_episodes(index.records, episode_filter), vocab, config, pipeline)

  def _start(self) -> None:
    seed = int(np.random.SeedSequence([self.pipeline.seed, self._restarts]).generate_state(1)[0])
    pipeline = dataclasses.replace(self.pipeline, seed=seed)
    buffer_bytes = pipeline.shuffle_buffer * 2 * self._bytes_per_step()
    logging.info("tf.data pipeline over %d episodes, seed %d, shuffle buffer %d transitions "
                 "(at most ~%.2f GiB of JPEGs)", len(self.records), seed, pipeline.shuffle_buffer,
                 buffer_bytes / 2**30)
    if buffer_bytes > pipeline.ram_budget_gb * 2**30:
      logging.warning("the shuffle buffer may hold up to %.2f GiB, more than ram_budget_gb=%s; "
                      "lower PipelineConfig.shuffle_buffer", buffer_bytes / 2**30,
                      pipeline.ram_budget_gb)
    self._iterator = transition_dataset(self.index, self.records, self.vocab, self.config,
                                        pipeline).as_numpy_iterator()
    self._pending: list[Batch] = []

  def _bytes_per_step(self) -> float:
    """Stored bytes per step (all cameras and fields: an upper bound on one frame's JPEG)."""
    builder = rlds_io.open_builder(self.index.builder_dir)
    total_bytes = sum(split.num_bytes for split in builder.info.splits.values())
    return total_bytes / max(1, self.index.report.steps)

  def _next_batch(self) -> Batch:
    arrays = next(self._iterator)
    return Batch(images=arrays["images"], states=arrays["states"], actions=arrays["actions"],
                 rewards=arrays["rewards"], masks=arrays["masks"],
                 next_images=arrays["next_images"], next_states=arrays["next_states"],
                 tasks=self.vocab.one_hot(arrays["task_ids"]))

  def sample(self, count: int) -> Batch:
    self._rows_drawn += count
    if not self._pending and count == self.pipeline.batch_size:
      return self._next_batch()
    available = sum(len(batch.rewards) for batch in self._pending)
    while available < count:
      self._pending.append(self._next_batch())
      available += self.pipeline.batch_size
    joined = concat_batches(self._pending)
    self._pending = [Batch(*(field[count:] for field in joined))] if available > count else []
    return Batch(*(field[:count] for field in joined))

  def get_state(self) -> dict:
    return {"seed": self.pipeline.seed, "restarts": self._restarts, "rows_drawn": self._rows_drawn}

  def set_state(self, state: dict) -> None:
    if state["seed"] != self.pipeline.seed:
      raise ValueError(f"RldsTransitionSource.set_state: state has seed {state['seed']}, this "
                       f"pipeline {self.pipeline.seed}")
    self._restarts = int(state["restarts"]) + 1
    self._rows_drawn = int(state["rows_drawn"])
    self._start()


def concat_batches(batches: Sequence[Batch]) -> Batch:
  """Row-wise concatenation of Batches (the single batch itself when there is one)."""
  if len(batches) == 1:
    return batches[0]
  return Batch(*(np.concatenate(fields) for fields in zip(*batches)))


def read_episodes(data_dir: str, name: str, *, config: TransitionConfig,
                  episode_filter: EpisodeFilter = EpisodeFilter(), version: str | None = None,
                  stored_image_size: int = 256, index_path: str | None = None,
                  num_threads: int = 2) -> list[tuple[Episode, str]]:
  """The selected episodes decoded (config.camera only, resized to config.image_size), each with
  its normalised task, in index order; validates the dataset first."""
  tf, _ = rlds_io.import_tf()
  index = load_index(data_dir, name, version=version, image_size=stored_image_size,
                     index_path=index_path, num_threads=num_threads)
  records = select_episodes(index.records, episode_filter)
  builder = rlds_io.open_builder(index.builder_dir)
  episodes = selected_episodes(builder, records, range(len(records)), num_threads=num_threads,
                               deterministic=True, seed=0)

  def decode_episode(episode, position):
    steps = rlds_io.batch_steps(tf, episode["steps"])
    frames = tf.map_fn(lambda jpeg: rlds_io.decode_and_resize(tf, jpeg, config.image_size),
                       steps["observation"][config.camera], fn_output_signature=tf.uint8)
    return {"position": position, "frames": frames, "states": steps["observation"]["state"],
            "actions": steps["action"], "instructions": steps["language_instruction"]}

  decoded = {}
  for item in episodes.map(decode_episode, num_parallel_calls=num_threads,
                           deterministic=True).as_numpy_iterator():
    position = int(item["position"])
    record = records[position]
    episode = Episode(images={config.camera: item["frames"]}, states=item["states"],
                      actions=item["actions"], language_instruction=record.instruction,
                      file_path=record.file_path, episode_id=record.episode_id,
                      truncated=record.truncated)
    decoded[position] = (episode, record.task)
  return [decoded[position] for position in sorted(decoded)]
