"""The per-episode metadata index of an RLDS dataset, cached beside the data, and episode selection.

Building the index is one sequential pass over the dataset with every image left JPEG-encoded:
per episode it reads the record, parses file_path, normalises scene and task, and decodes only
the first and last frame of each camera at 1/8 scale (JPEG DCT scaling) to tell real cameras
from zero padding (the published has_image_* flags are always False). The same pass runs the
validation checks (`validate.check_episode`), so the cache holds both the records and the
`ValidationReport`; it is keyed by the dataset's TFDS metadata and the check settings, and is
rebuilt when either changes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import re
from typing import Callable, Iterable, Sequence, TypeVar

import numpy as np

from ptr_jax.data import layout as layout_lib
from ptr_jax.data import metadata, rlds_io, validate
from ptr_jax.data.episode import ACTION_DIMS, CAMERA_KEYS, STATE_DIMS
from ptr_jax.types import ActionBounds

INDEX_FORMAT_VERSION = 1
INDEX_FILENAME = "ptr_metadata_index.json"
# A camera holds a real image when a decoded (1/8-scale) first or last frame has a pixel above
# this level; JPEG-encoded all-zero padding frames decode to (near) zero everywhere.
CAMERA_PIXEL_THRESHOLD = 8


def record_key(file_path: str, episode_id: int) -> str:
  """The unique identity of an episode: "file_path#episode_id"."""
  return f"{file_path}#{int(episode_id)}"


@dataclasses.dataclass(frozen=True)
class EpisodeRecord:
  """Metadata of one stored episode (no images).

  split: the TFDS split holding it. scene: normalised scene folder; task: normalised
  instruction, or the normalised task folder when the instruction is empty. length: steps T.
  cameras: camera keys whose frames are real images.
  """

  split: str
  file_path: str
  episode_id: int
  collection: str
  scene_folder: str
  scene: str
  task_folder: str
  task: str
  instruction: str
  length: int
  cameras: tuple[str, ...]

  @property
  def key(self) -> str:
    return record_key(self.file_path, self.episode_id)


@dataclasses.dataclass(frozen=True)
class DatasetIndex:
  """Every episode's record plus the validation report of the whole dataset."""

  builder_dir: str
  image_size: int
  records: tuple[EpisodeRecord, ...]
  report: validate.ValidationReport


def load_index(data_dir: str, name: str, *, version: str | None = None,
               image_size: int = layout_lib.BRIDGE_IMAGE_SIZE,
               action_bounds: ActionBounds = ActionBounds(), index_path: str | None = None,
               rebuild: bool = False, num_threads: int = 2,
               require_valid: bool = True) -> DatasetIndex:
  """The index of data_dir/name/version, from its cache when the cache is current.

  image_size: the stored frame size the layout must have (256 for bridge).
  index_path: where the cache lives (default: beside the data, <builder_dir>/
    ptr_metadata_index.json); when that is not writable the index is rebuilt on each call.
  require_valid: raise validate.DataValidationError, listing every problem, for a bad dataset.
  """
  builder_dir = rlds_io.builder_directory(data_dir, name, version)
  index_path = index_path or os.path.join(builder_dir, INDEX_FILENAME)
  fingerprint = _fingerprint(builder_dir, image_size, action_bounds)
  index = None if rebuild else _read_cache(index_path, fingerprint, builder_dir, image_size)
  if index is None:
    index = build_index(builder_dir, image_size=image_size, action_bounds=action_bounds,
                        num_threads=num_threads)
    if index.records or not index.report.problems:
      _write_cache(index_path, fingerprint, index)
  if require_valid:
    validate.require_valid(index.report)
  return index


def build_index(builder_dir: str, *, image_size: int = layout_lib.BRIDGE_IMAGE_SIZE,
                action_bounds: ActionBounds = ActionBounds(), num_threads: int = 2) -> DatasetIndex:
  """Scan a dataset once: layout check, then records and problems for every episode."""
  builder = rlds_io.open_builder(builder_dir)
  layout_problems = layout_lib.compare_layouts(rlds_io.features_layout(builder.info.features),
                                               layout_lib.expected_layout(image_size))
  if layout_problems:
    episodes = sum(split.num_examples for split in builder.info.splits.values())
    report = validate.ValidationReport(
        dataset=builder_dir, episodes=episodes, steps=0, scenes=[], tasks=[], cameras=[],
        action_min=[], action_max=[], state_min=[], state_max=[], problems=layout_problems)
    return DatasetIndex(builder_dir, image_size, (), report)

  records, problems = [], []
  ranges = {key: (np.full(dims, np.inf), np.full(dims, -np.inf))
            for key, dims in (("action", ACTION_DIMS), ("state", STATE_DIMS))}
  for split in sorted(builder.info.splits.keys()):
    for summary in _episode_summaries(builder, split, num_threads):
      record, episode_problems = _record_from_summary(split, summary, action_bounds)
      records.append(record)
      problems.extend(episode_problems)
      for key, (low, high) in ranges.items():
        values = summary[key]
        finite = np.isfinite(values)
        np.minimum(low, np.min(values, axis=0, where=finite, initial=np.inf), out=low)
        np.maximum(high, np.max(values, axis=0, where=finite, initial=-np.inf), out=high)
  keys = [record.key for record in records]
  if len(set(keys)) != len(keys):
    duplicates = sorted({key for key in keys if keys.count(key) > 1})
    problems.append(f"duplicate (file_path, episode_id) for {len(duplicates)} episodes, e.g. "
                    f"{duplicates[0]}")
  report = validate.ValidationReport(
      dataset=builder_dir, episodes=len(records), steps=sum(record.length for record in records),
      scenes=sorted({record.scene for record in records if record.scene}),
      tasks=sorted({record.task for record in records if record.task}),
      cameras=sorted({camera for record in records for camera in record.cameras}),
      action_min=_finite_list(ranges["action"][0]), action_max=_finite_list(ranges["action"][1]),
      state_min=_finite_list(ranges["state"][0]), state_max=_finite_list(ranges["state"][1]),
      problems=problems)
  return DatasetIndex(builder_dir, image_size, tuple(records), report)


def _finite_list(values: np.ndarray) -> list[float]:
  return [float(value) for value in values] if np.isfinite(values).all() else []


def _episode_summaries(builder, split: str, num_threads: int):
  """Numpy summaries of each episode of a split, in storage order (images never fully decoded)."""
  tf, _ = rlds_io.import_tf()

  def camera_peak(jpegs):
    count = tf.shape(jpegs)[0]

    def peak():
      first = tf.io.decode_jpeg(jpegs[0], channels=3, ratio=8)
      last = tf.io.decode_jpeg(jpegs[count - 1], channels=3, ratio=8)
      return tf.maximum(tf.reduce_max(first), tf.reduce_max(last))

    return tf.cond(count > 0, peak, lambda: tf.constant(0, tf.uint8))

  def summarise(episode):
    steps = rlds_io.batch_steps(tf, episode["steps"])
    observation = steps["observation"]
    return {
        "file_path": episode["episode_metadata"]["file_path"],
        "episode_id": episode["episode_metadata"]["episode_id"],
        "instruction": steps["language_instruction"],
        "action": steps["action"],
        "state": observation["state"],
        "reward": steps["reward"],
        "discount": steps["discount"],
        "is_first": steps["is_first"],
        "is_last": steps["is_last"],
        "language_embedding_finite": tf.reduce_all(
            tf.math.is_finite(steps["language_embedding"]), axis=1),
        "camera_peaks": tf.stack([camera_peak(observation[camera]) for camera in CAMERA_KEYS]),
    }

  episodes = rlds_io.episode_dataset(builder, [split], num_threads=num_threads,
                                     deterministic=True, seed=0)
  episodes = episodes.map(summarise, num_parallel_calls=num_threads, deterministic=True)
  yield from episodes.prefetch(num_threads).as_numpy_iterator()


def _record_from_summary(split: str, summary: dict, action_bounds: ActionBounds
                         ) -> tuple[EpisodeRecord, list[str]]:
  file_path = summary["file_path"].decode()
  episode_id = int(summary["episode_id"])
  where = f"{file_path} (episode_id {episode_id})"
  problems = validate.check_episode(where, summary, action_bounds)
  instruction = next((text.decode() for text in summary["instruction"] if text), "")
  try:
    source = metadata.parse_file_path(file_path)
  except ValueError as error:
    problems.append(f"{where}: {error}")
    source = metadata.SourcePath("", "", "", "", "")
  try:
    task = metadata.normalize_task(instruction, source.task_folder)
  except ValueError:
    problems.append(f"{where}: empty language_instruction and no task folder to name the task")
    task = ""
  record = EpisodeRecord(
      split=split, file_path=file_path, episode_id=episode_id, collection=source.collection,
      scene_folder=source.scene_folder,
      scene=metadata.normalize_scene(source.scene_folder) if source.scene_folder else "",
      task_folder=source.task_folder, task=task, instruction=instruction,
      length=int(summary["action"].shape[0]),
      cameras=tuple(camera for camera, peak in zip(CAMERA_KEYS, summary["camera_peaks"])
                    if peak > CAMERA_PIXEL_THRESHOLD))
  return record, problems


def _fingerprint(builder_dir: str, image_size: int, action_bounds: ActionBounds) -> dict:
  digest = hashlib.sha256()
  for filename in ("dataset_info.json", "features.json"):
    path = os.path.join(builder_dir, filename)
    if os.path.exists(path):
      with open(path, "rb") as file:
        digest.update(file.read())
  return {"format": INDEX_FORMAT_VERSION, "tfds_metadata_sha256": digest.hexdigest(),
          "image_size": image_size,
          "action_bounds": [list(action_bounds.low), list(action_bounds.high)],
          "camera_pixel_threshold": CAMERA_PIXEL_THRESHOLD}


def _read_cache(index_path: str, fingerprint: dict, builder_dir: str,
                image_size: int) -> DatasetIndex | None:
  try:
    with open(index_path) as file:
      cached = json.load(file)
  except (OSError, ValueError):
    return None
  if cached.get("fingerprint") != fingerprint:
    return None
  records = tuple(EpisodeRecord(**{**record, "cameras": tuple(record["cameras"])})
                  for record in cached["records"])
  report = validate.ValidationReport.from_json({**cached["report"], "dataset": builder_dir})
  return DatasetIndex(builder_dir, image_size, records, report)


def _write_cache(index_path: str, fingerprint: dict, index: DatasetIndex) -> None:
  """Write atomically (temporary file + rename); an unwritable location only logs a warning."""
  content = {"fingerprint": fingerprint,
             "records": [dataclasses.asdict(record) for record in index.records],
             "report": index.report.to_json()}
  temporary = f"{index_path}.tmp-{os.getpid()}"
  try:
    with open(temporary, "w") as file:
      json.dump(content, file)
    os.replace(temporary, index_path)
  except OSError as error:
    logging.warning("could not cache the metadata index at %s (%s); pass index_path to cache it "
                    "elsewhere", index_path, error)


@dataclasses.dataclass(frozen=True)
class EpisodeFilter:
  """Which episodes to use, decided from the index before any frame is decoded.

  tasks / scenes: keep only these (normalised on the way in, so "datacol1_toykitchen6" and
    "toykitchen6" select the same scene); None keeps all. exclude_tasks / exclude_scenes: drop
    these. task_pattern: a regular expression that must match (re.search) the task or the task
    folder, e.g. "pnp|put .* in" for pick-and-place. splits: TFDS splits to read (None = all).
    min_length: shortest usable episode (a transition needs 2 steps).
  """

  tasks: tuple[str, ...] | None = None
  exclude_tasks: tuple[str, ...] = ()
  task_pattern: str | None = None
  scenes: tuple[str, ...] | None = None
  exclude_scenes: tuple[str, ...] = ()
  splits: tuple[str, ...] | None = None
  min_length: int = 2

  def accepts(self, record: EpisodeRecord) -> bool:
    def tasks_of(names):
      return {metadata.normalize_task(name) for name in names}

    def scenes_of(names):
      return {metadata.normalize_scene(name) for name in names}

    return (record.length >= self.min_length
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
