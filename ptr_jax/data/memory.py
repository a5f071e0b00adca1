"""A TF-free, in-memory PTR dataset: decoded frames and labelled transitions as numpy arrays.

This is the path of the simulated experiments and of every run on a machine without TensorFlow (the
GPU machines here; the full-scale bridge configs stream their prior with tf.data instead,
`pipeline.RldsTransitionSource`): simulator episodes go straight in (`from_episodes`), or an RLDS
dataset is read once on a TF machine (`from_rlds`, which imports TensorFlow lazily). Labels come
from `labels.label_episode`, the code the tf.data pipeline calls, so both paths yield the same
transitions as the same `Batch`.

Frames are stored once per step; s' is an index into the same frame array, so the memory cost is
one frame per step (128x128x3 uint8 = 48 KiB).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Iterable, Sequence

import numpy as np

from ptr_jax.data import metadata
from ptr_jax.data.episode import Episode
from ptr_jax.data.filters import EpisodeFilter, split_by_episode
from ptr_jax.data.index import record_key
from ptr_jax.data.labels import TransitionConfig, label_episode, resize_frames
from ptr_jax.data.validate import DataValidationError, check_episode
from ptr_jax.data.vocab import TaskVocabulary
from ptr_jax.types import Batch


def episode_task(episode: Episode) -> str:
  """The normalised task of an episode: its instruction, else the task folder of its file_path."""
  return metadata.normalize_task(episode.language_instruction,
                                 metadata.parse_file_path(episode.file_path).task_folder)


@dataclasses.dataclass(frozen=True, eq=False)
class InMemoryDataset:
  """Transitions of whole episodes, steps of all episodes concatenated (N steps in total).

  images:         (N, H, W, 3) uint8, frame of the configured camera at each step
  states:         (N, 7) float32
  actions:        (N, A) float32 in [-1, 1]
  rewards, masks: (N,) float32 (see `labels`)
  next_rows:      (N,) int64, the row holding s' (the row itself at an episode's final step)
  task_ids:       (N,) int32 ids in `vocab`
  episode_starts: (E + 1,) int64, episode e owns rows episode_starts[e]:episode_starts[e + 1]
  episode_keys:   E strings "file_path#episode_id"
  """

  images: np.ndarray
  states: np.ndarray
  actions: np.ndarray
  rewards: np.ndarray
  masks: np.ndarray
  next_rows: np.ndarray
  task_ids: np.ndarray
  episode_starts: np.ndarray
  episode_keys: tuple[str, ...]
  vocab: TaskVocabulary
  config: TransitionConfig

  @classmethod
  def from_episodes(cls, episodes: Iterable[Episode], *, vocab: TaskVocabulary | None = None,
                    config: TransitionConfig = TransitionConfig(),
                    task_of: Callable[[Episode], str] = episode_task) -> "InMemoryDataset":
    """Label and store episodes (e.g. straight from the simulator).

    vocab: maps each episode's task (task_of(episode), by default its normalised instruction or
      task folder) to an id; None builds one from the episodes' tasks.
    Raises DataValidationError listing every problem (one-step episodes, actions or states of
    the wrong shape or dtype, non-finite values, a missing camera, frames smaller than
    config.image_size), and ValueError for unknown tasks. Actions beyond config.action_bounds
    are no problem: normalisation clips them.
    """
    episodes = list(episodes)
    if not episodes:
      raise ValueError("InMemoryDataset.from_episodes: no episodes")
    problems = []
    for episode in episodes:
      where = f"{episode.file_path} (episode_id {episode.episode_id})"
      length = len(episode)
      problems += check_episode(where, {
          "action": episode.actions, "state": episode.states, "reward": np.zeros(length),
          "discount": np.ones(length), "is_first": np.arange(length) == 0,
          "is_last": (np.arange(length) == length - 1) & (not episode.truncated)})
      if config.camera not in episode.images:
        problems.append(f"{where}: no {config.camera} frames (cameras: {sorted(episode.images)})")
        continue
      frame_shape = np.shape(episode.images[config.camera])[1:3]
      if min(frame_shape) < config.image_size:
        problems.append(f"{where}: {config.camera} frames of {'x'.join(map(str, frame_shape))}, "
                        f"smaller than image_size {config.image_size} (frames are not upsampled: "
                        f"generate the data at that size, launch.generate_data --image_size)")
    if problems:
      raise DataValidationError(f"{len(problems)} problem(s) in the episodes:\n" +
                                "\n".join(f"  - {problem}" for problem in problems))
    tasks = [task_of(episode) for episode in episodes]
    vocab = vocab or TaskVocabulary.build(tasks)
    task_ids = vocab.ids(tasks)

    lengths = np.asarray([len(episode) for episode in episodes], np.int64)
    episode_starts = np.concatenate([[0], np.cumsum(lengths)])
    labels = [label_episode(episode.actions, config, truncated=episode.truncated)
              for episode in episodes]
    return cls(
        images=np.concatenate([resize_frames(episode.images[config.camera], config.image_size)
                               for episode in episodes]),
        states=np.concatenate([np.asarray(episode.states, np.float32) for episode in episodes]),
        actions=np.concatenate([label.actions for label in labels]),
        rewards=np.concatenate([label.rewards for label in labels]),
        masks=np.concatenate([label.masks for label in labels]),
        next_rows=np.concatenate([start + label.next_steps
                                  for start, label in zip(episode_starts, labels)]),
        task_ids=np.repeat(task_ids, lengths).astype(np.int32),
        episode_starts=episode_starts,
        episode_keys=tuple(record_key(episode.file_path, episode.episode_id)
                           for episode in episodes),
        vocab=vocab, config=config)

  @classmethod
  def from_rlds(cls, data_dir: str, name: str, *, vocab: TaskVocabulary | None = None,
                config: TransitionConfig = TransitionConfig(),
                episode_filter: EpisodeFilter = EpisodeFilter(), version: str | None = None,
                stored_image_size: int = 256, index_path: str | None = None,
                num_threads: int = 2) -> "InMemoryDataset":
    """Read the episodes `episode_filter` selects from an RLDS dataset (needs TensorFlow).

    The dataset is validated first (DataValidationError lists every problem). Frames are decoded
    and resized by the same TF function as the tf.data pipeline; tasks are the index's
    normalised tasks. stored_image_size: the frame size the stored layout must have.
    """
    from ptr_jax.data import pipeline  # imports TensorFlow lazily
    episodes = pipeline.read_episodes(
        data_dir, name, config=config, episode_filter=episode_filter, version=version,
        stored_image_size=stored_image_size, index_path=index_path, num_threads=num_threads)
    tasks = {record_key(episode.file_path, episode.episode_id): task for episode, task in episodes}
    return cls.from_episodes([episode for episode, _ in episodes], vocab=vocab, config=config,
                             task_of=lambda episode: tasks[record_key(episode.file_path,
                                                                      episode.episode_id)])

  @property
  def num_transitions(self) -> int:
    return int(self.rewards.shape[0])

  @property
  def num_episodes(self) -> int:
    return len(self.episode_keys)

  def rows(self, rows: np.ndarray) -> Batch:
    """The transitions at `rows` ((B,) ints) as a Batch of B."""
    rows = np.asarray(rows, np.int64)
    next_rows = self.next_rows[rows]
    return Batch(images=self.images[rows], states=self.states[rows], actions=self.actions[rows],
                 rewards=self.rewards[rows], masks=self.masks[rows],
                 next_images=self.images[next_rows], next_states=self.states[next_rows],
                 tasks=self.vocab.one_hot(self.task_ids[rows]))

  def sample(self, count: int, rng: np.random.Generator) -> Batch:
    """`count` transitions drawn uniformly with replacement."""
    return self.rows(self.sample_rows(count, rng))

  def sample_rows(self, count: int, rng: np.random.Generator) -> np.ndarray:
    """The (count,) row indices that `sample` draws with the same generator state."""
    return rng.integers(0, self.num_transitions, size=count)

  def sampler(self, seed: int) -> "InMemorySampler":
    return InMemorySampler(self, seed)

  def trajectories(self) -> list[Batch]:
    """Every episode as one Batch of its T steps in time order (held-out checkpoint selection)."""
    return [self.rows(np.arange(start, stop))
            for start, stop in zip(self.episode_starts[:-1], self.episode_starts[1:])]

  def episodes_subset(self, positions: Sequence[int]) -> "InMemoryDataset":
    """A dataset of the episodes at `positions` (indices into episode_keys), in that order."""
    spans = [np.arange(self.episode_starts[p], self.episode_starts[p + 1]) for p in positions]
    if not spans:
      raise ValueError("episodes_subset: no episodes selected")
    rows = np.concatenate(spans)
    lengths = np.asarray([span.size for span in spans], np.int64)
    episode_starts = np.concatenate([[0], np.cumsum(lengths)])
    # Rows move, so each s' index is rebased from its old episode start to the new one.
    old_starts = np.repeat(self.episode_starts[list(positions)], lengths)
    new_starts = np.repeat(episode_starts[:-1], lengths)
    return dataclasses.replace(
        self, images=self.images[rows], states=self.states[rows], actions=self.actions[rows],
        rewards=self.rewards[rows], masks=self.masks[rows],
        next_rows=self.next_rows[rows] - old_starts + new_starts, task_ids=self.task_ids[rows],
        episode_starts=episode_starts,
        episode_keys=tuple(self.episode_keys[p] for p in positions))

  def split(self, val_fraction: float, seed: int) -> tuple["InMemoryDataset", "InMemoryDataset"]:
    """Seeded (train, val) split by whole episode (`filters.split_by_episode`)."""
    train, val = split_by_episode(list(range(self.num_episodes)), val_fraction, seed,
                                  key=lambda position: self.episode_keys[position])
    return self.episodes_subset(train), self.episodes_subset(val)


class InMemorySampler:
  """Uniform sampling from an InMemoryDataset with a resumable numpy generator."""

  def __init__(self, dataset: InMemoryDataset, seed: int):
    self.dataset = dataset
    self._rng = np.random.default_rng(seed)

  def sample(self, count: int) -> Batch:
    return self.dataset.sample(count, self._rng)

  def sample_rows(self, count: int) -> np.ndarray:
    """The rows `sample(count)` would gather, drawn from the same generator: a caller holding the
    dataset elsewhere (on the accelerator, `ptr_jax.dispatch`) gathers exactly those rows."""
    return self.dataset.sample_rows(count, self._rng)

  def get_state(self) -> dict:
    """JSON-ready generator state (plain ints and strings)."""
    return {"bit_generator": self._rng.bit_generator.state}

  def set_state(self, state: dict) -> None:
    self._rng.bit_generator.state = state["bit_generator"]
