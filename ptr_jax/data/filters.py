"""Which episodes a run uses, decided from the metadata index before any frame is decoded, and
seeded train / validation splits of whole episodes."""

from __future__ import annotations

import dataclasses
import hashlib
import re
from typing import Callable, Iterable, Sequence, TypeVar

from ptr_jax.data import metadata
from ptr_jax.data.index import EpisodeRecord


@dataclasses.dataclass(frozen=True)
class EpisodeFilter:
  """Which episodes to use, decided from the index before any frame is decoded.

  tasks / scenes: keep only these (normalised on the way in, so "datacol1_toykitchen6" and
    "toykitchen6" select the same scene); None keeps all. exclude_tasks / exclude_scenes: drop
    these. task_pattern: a regular expression that must match (re.search) the task or the task
    folder, e.g. "pnp|put .* in" for pick-and-place. splits: TFDS splits to read (None = all).
    min_length: shortest usable episode (a transition needs 2 steps).
    drop_truncated: leave out truncated episodes (no is_last step; see `labels`).
  """

  tasks: tuple[str, ...] | None = None
  exclude_tasks: tuple[str, ...] = ()
  task_pattern: str | None = None
  scenes: tuple[str, ...] | None = None
  exclude_scenes: tuple[str, ...] = ()
  splits: tuple[str, ...] | None = None
  min_length: int = 2
  drop_truncated: bool = False

  def describe(self) -> str:
    """The fields that differ from the defaults ("every episode" when none does)."""
    fields = [f"{field.name}={getattr(self, field.name)!r}" for field in dataclasses.fields(self)
              if getattr(self, field.name) != field.default]
    return ", ".join(fields) or "every episode"

  def accepts(self, record: EpisodeRecord) -> bool:
    def tasks_of(names):
      return {metadata.normalize_task(name) for name in names}

    def scenes_of(names):
      return {metadata.normalize_scene(name) for name in names}

    return (record.length >= self.min_length
            and not (self.drop_truncated and record.truncated)
            and (self.splits is None or record.split in self.splits)
            and (self.tasks is None or record.task in tasks_of(self.tasks))
            and record.task not in tasks_of(self.exclude_tasks)
            and (self.task_pattern is None or bool(re.search(self.task_pattern, record.task))
                 or bool(re.search(self.task_pattern, record.task_folder)))
            and (self.scenes is None or record.scene in scenes_of(self.scenes))
            and record.scene not in scenes_of(self.exclude_scenes))


def select_episodes(records: Iterable[EpisodeRecord],
                    episode_filter: EpisodeFilter) -> list[EpisodeRecord]:
  """The records the filter accepts, in index order."""
  return [record for record in records if episode_filter.accepts(record)]


Item = TypeVar("Item")


def split_by_episode(items: Sequence[Item], val_fraction: float, seed: int,
                     key: Callable[[Item], str] = lambda record: record.key
                     ) -> tuple[list[Item], list[Item]]:
  """Seeded train/validation split of whole episodes: (train, val), each in input order.

  Episodes are ranked by a hash of (seed, key) and the first round(n * val_fraction) go to
  validation (at least one when val_fraction > 0 and n >= 2, never all), so an episode's side
  depends only on its key, the seed and n, not on the order of `items`.
  """
  if not 0.0 <= val_fraction < 1.0:
    raise ValueError(f"split_by_episode: val_fraction must be in [0, 1), got {val_fraction}")
  count = len(items)
  num_val = int(round(count * val_fraction))
  if val_fraction > 0 and count >= 2:
    num_val = min(max(num_val, 1), count - 1)
  ranked = sorted(range(count), key=lambda position: hashlib.sha256(
      f"{seed}:{key(items[position])}".encode()).digest())
  val_positions = set(ranked[:num_val])
  train = [item for position, item in enumerate(items) if position not in val_positions]
  val = [item for position, item in enumerate(items) if position in val_positions]
  return train, val
