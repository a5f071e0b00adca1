"""The per-episode metadata index of an RLDS dataset, cached (episode selection: `filters`).

Building the index is one sequential pass over the dataset with every image left JPEG-encoded:
per episode it reads the record, parses file_path, normalises scene and task, and decodes only
the first and last frame of each camera at 1/8 scale (JPEG DCT scaling) to tell real cameras
from zero padding (the published has_image_* flags are always False). The same pass runs the
validation checks (`validate.check_episode`) and gathers the action statistics
(`statistics.ActionStatistics`), so the cache holds the records, the `ValidationReport` and the
statistics that "dataset" action normalisation reads.

Damaged files. Each TFRecord shard is read on its own, so a read error (a truncated or
corrupted record: TensorFlow's DataLossError; a shard holding fewer episodes than
dataset_info.json records) becomes a problem naming the shard file and the position of the
episode it stopped at. The other shards are still indexed.

The cache is keyed on the content it indexes: the name, size and modification time of every
file in the builder directory (shards, dataset_info.json, features.json), plus the image size
and the index format. A shard truncated or rewritten after caching therefore rebuilds the index
(and replaces the stale cache) instead of being reported clean. It lives at `index_path` when
given; else a cache beside the data (<builder_dir>/ptr_metadata_index.json) is read when one is
there, and one is written there only when asked (cache_beside_data=True, `launch.validate_data
--cache_beside_data`) or to refresh the one already there; otherwise the index goes to the user
cache, <$XDG_CACHE_HOME or ~/.cache>/ptr_jax/index/. Nothing else is ever written beside the data.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import re
from typing import Sequence

import numpy as np

from ptr_jax.data import layout as layout_lib
from ptr_jax.data import metadata, rlds_io, validate
from ptr_jax.data.episode import CAMERA_KEYS
from ptr_jax.data.statistics import ActionStatistics
from ptr_jax.types import ActionBounds

INDEX_FORMAT_VERSION = 2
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

  split: the TFDS split holding it. layout: its file_path layout ("v1", "v2"; "" when the path
  is in none). scene: normalised scene folder; task: normalised instruction, or the normalised
  task folder when the instruction is empty. length: steps T. cameras: camera keys whose frames
  are real images. truncated: no step has is_last (see `labels`).
  """

  split: str
  file_path: str
  episode_id: int
  layout: str
  collection: str
  scene_folder: str
  scene: str
  task_folder: str
  task: str
  instruction: str
  length: int
  cameras: tuple[str, ...]
  truncated: bool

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
               cache_beside_data: bool = False, rebuild: bool = False, num_threads: int = 2,
               require_valid: bool = True) -> DatasetIndex:
  """The index of data_dir/name/version, from its cache when the cache is current.

  image_size: the stored frame size the layout must have (256 for bridge).
  action_bounds: bounds whose clipped steps the report counts, besides the dataset's and the
    WidowX's (e.g. a config's data.action_low / action_high); a cache without them is rebuilt.
  index_path / cache_beside_data: where the cache lives (module docstring); an unwritable
    location logs a warning (beside the data, the user cache is used instead).
  require_valid: raise validate.DataValidationError, listing every problem, for a bad dataset.
  """
  builder_dir = rlds_io.builder_directory(data_dir, name, version)
  fingerprint = _fingerprint(builder_dir, image_size)
  readable, writable = cache_paths(builder_dir, index_path, cache_beside_data)
  index, read_from = None, None
  for path in [] if rebuild else readable:
    index = _read_cache(path, fingerprint, builder_dir, image_size, action_bounds)
    if index is not None:
      read_from = path
      break
  if index is None:
    index = build_index(builder_dir, image_size=image_size, action_bounds=action_bounds,
                        num_threads=num_threads)
  if read_from != writable[0] and (read_from is None or cache_beside_data):
    # Beside the data first when chosen; a read-only dataset then falls back to the user cache.
    any(_write_cache(path, fingerprint, index) for path in writable)
  if require_valid:
    validate.require_valid(index.report)
  return index


def cache_paths(builder_dir: str, index_path: str | None = None,
                cache_beside_data: bool = False) -> tuple[list[str], list[str]]:
  """(paths a current cache is read from, in order; the paths a rebuilt index is written to,
  the first writable one)."""
  if index_path:
    return [index_path], [index_path]
  beside = os.path.join(builder_dir, INDEX_FILENAME)
  cache_home = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
  directory = os.path.abspath(builder_dir)
  digest = hashlib.sha256(directory.encode()).hexdigest()[:12]
  dataset, version = os.path.basename(os.path.dirname(directory)), os.path.basename(directory)
  user = os.path.join(cache_home, "ptr_jax", "index", f"{dataset}-{version}-{digest}.json")
  writable = [beside, user] if cache_beside_data or os.path.exists(beside) else [user]
  return [beside, user], writable


def build_index(builder_dir: str, *, image_size: int = layout_lib.BRIDGE_IMAGE_SIZE,
                action_bounds: ActionBounds = ActionBounds(), num_threads: int = 2) -> DatasetIndex:
  """Scan a dataset once: layout check, then records and problems for every episode, shard by
  shard (read errors name the shard file)."""
  tf, _ = rlds_io.import_tf()
  builder = rlds_io.open_builder(builder_dir)
  layout_problems = layout_lib.compare_layouts(rlds_io.features_layout(builder.info.features),
                                               layout_lib.expected_layout(image_size))
  if layout_problems:
    episodes = sum(split.num_examples for split in builder.info.splits.values())
    report = validate.ValidationReport.failed(builder_dir, layout_problems, episodes)
    return DatasetIndex(builder_dir, image_size, (), report)

  records, problems, actions, states = [], [], [], []
  for split in sorted(builder.info.splits.keys()):
    info = builder.info.splits[split]
    start = 0
    for shard_path, expected in zip(info.filepaths, info.shard_lengths):
      read, last_key = 0, ""
      try:
        for summary in _episode_summaries(builder, split, start, start + expected, num_threads):
          record, episode_problems = _record_from_summary(split, summary)
          records.append(record)
          problems.extend(episode_problems)
          if not episode_problems:
            actions.append(summary["action"])
            states.append(summary["state"])
          read, last_key = read + 1, record.key
      except tf.errors.OpError as error:
        # A damaged record is a DataLossError; a file cut at a record boundary fails TFDS's
        # check of the shard length dataset_info.json records (FailedPreconditionError).
        problems.append(_read_problem(os.fspath(shard_path), read, expected, last_key, error))
      start += expected
  keys = [record.key for record in records]
  if len(set(keys)) != len(keys):
    duplicates = sorted({key for key in keys if keys.count(key) > 1})
    problems.append(f"duplicate (file_path, episode_id) for {len(duplicates)} episodes, e.g. "
                    f"{duplicates[0]}")
  report = make_report(builder_dir, records, problems, actions, states, action_bounds)
  return DatasetIndex(builder_dir, image_size, tuple(records), report)


def _read_problem(shard_path: str, read: int, expected: int, last_key: str, error) -> str:
  message = str(getattr(error, "message", error)).strip().splitlines()[0]
  # TensorFlow wraps the reader's words in the name of the op that failed.
  message = re.sub(r"\{\{function_node [^}]*\}\}\s*|\s*\[Op:[^\]]*\].*$", "", message)[:200]
  where = (f"at its episode {read} (counting from 0), after {last_key}" if read
           else "at its first episode")
  return (f"{shard_path}: unreadable {where}; {expected - read} of its {expected} episodes are "
          f"not indexed ({type(error).__name__}: {message}): the file is damaged (truncated or "
          "corrupted); re-download or re-write the dataset")


def make_report(dataset: str, records: Sequence[EpisodeRecord], problems: list[str],
                actions: Sequence[np.ndarray], states: Sequence[np.ndarray],
                action_bounds: ActionBounds = ActionBounds()) -> validate.ValidationReport:
  """The report of a dataset from its records, its problems and the (T, 7) action and state
  arrays of its episodes without problems (statistics and ranges cover those)."""
  scene_counts: dict[str, list[int]] = {}
  task_counts: dict[str, list[int]] = {}
  layouts: dict[str, int] = {}
  for record in records:
    for counts, name in ((scene_counts, record.scene), (task_counts, record.task)):
      if name:
        entry = counts.setdefault(name, [0, 0])
        entry[0] += 1
        entry[1] += record.length
    if record.layout:
      layouts[record.layout] = layouts.get(record.layout, 0) + 1
  truncated = [record for record in records if record.truncated]
  statistics = None
  if actions:
    statistics = ActionStatistics.from_actions(np.concatenate(actions),
                                               requested=[action_bounds]).to_json()
  state_min = state_max = []
  if states:
    all_states = np.concatenate(states)
    state_min = [float(value) for value in all_states.min(axis=0)]
    state_max = [float(value) for value in all_states.max(axis=0)]
  return validate.ValidationReport(
      dataset=dataset, episodes=len(records), steps=sum(record.length for record in records),
      layouts=dict(sorted(layouts.items())), scenes=sorted(scene_counts),
      tasks=sorted(task_counts), scene_counts=dict(sorted(scene_counts.items())),
      task_counts=dict(sorted(task_counts.items())),
      cameras=sorted({camera for record in records for camera in record.cameras}),
      truncated=len(truncated), truncated_example=truncated[0].key if truncated else "",
      action_statistics=statistics, state_min=state_min, state_max=state_max,
      problems=list(problems))


def _episode_summaries(builder, split: str, start: int, stop: int, num_threads: int):
  """Numpy summaries of episodes start..stop-1 of a split, in storage order (images never fully
  decoded)."""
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

  episodes = rlds_io.episode_range_dataset(builder, split, start, stop, num_threads=num_threads)
  episodes = episodes.map(summarise, num_parallel_calls=num_threads, deterministic=True)
  yield from episodes.prefetch(num_threads).as_numpy_iterator()


def _record_from_summary(split: str, summary: dict) -> tuple[EpisodeRecord, list[str]]:
  file_path = summary["file_path"].decode()
  episode_id = int(summary["episode_id"])
  where = f"{file_path} (episode_id {episode_id})"
  problems = validate.check_episode(where, summary)
  instruction = next((text.decode() for text in summary["instruction"] if text), "")
  record = episode_record(split, file_path, episode_id, instruction,
                          length=int(summary["action"].shape[0]),
                          cameras=tuple(camera for camera, peak
                                        in zip(CAMERA_KEYS, summary["camera_peaks"])
                                        if peak > CAMERA_PIXEL_THRESHOLD),
                          truncated=validate.is_truncated(summary["is_last"]), problems=problems)
  return record, problems


def episode_record(split: str, file_path: str, episode_id: int, instruction: str, *,
                   length: int, cameras: tuple[str, ...], truncated: bool,
                   problems: list[str]) -> EpisodeRecord:
  """The record of one episode; an unparsable file_path or a nameless task is appended to
  `problems` (and leaves the fields it would give empty)."""
  where = f"{file_path} (episode_id {episode_id})"
  try:
    source = metadata.parse_file_path(file_path)
  except ValueError as error:
    problems.append(f"{where}: {error}")
    source = metadata.SourcePath("", "", "", "", "", "")
  try:
    task = metadata.normalize_task(instruction, source.task_folder)
  except ValueError:
    problems.append(f"{where}: empty language_instruction and no task folder to name the task")
    task = ""
  return EpisodeRecord(
      split=split, file_path=file_path, episode_id=episode_id, layout=source.layout,
      collection=source.collection, scene_folder=source.scene_folder,
      scene=metadata.normalize_scene(source.scene_folder) if source.scene_folder else "",
      task_folder=source.task_folder, task=task, instruction=instruction, length=length,
      cameras=cameras, truncated=truncated)


def _is_cache_file(filename: str) -> bool:
  return filename == INDEX_FILENAME or filename.startswith(f"{INDEX_FILENAME}.tmp-")


def _fingerprint(builder_dir: str, image_size: int) -> dict:
  """What the cache is keyed on: every data and metadata file's name, size and mtime."""
  files = []
  for entry in sorted(os.scandir(builder_dir), key=lambda entry: entry.name):
    if entry.is_file() and not _is_cache_file(entry.name):
      stat = entry.stat()
      files.append([entry.name, stat.st_size, stat.st_mtime_ns])
  return {"format": INDEX_FORMAT_VERSION, "image_size": image_size,
          "camera_pixel_threshold": CAMERA_PIXEL_THRESHOLD, "files": files}


def _read_cache(index_path: str, fingerprint: dict, builder_dir: str, image_size: int,
                action_bounds: ActionBounds) -> DatasetIndex | None:
  """The cached index when it is current and counts `action_bounds`' clipping, else None."""
  try:
    with open(index_path) as file:
      cached = json.load(file)
    if cached.get("fingerprint") != fingerprint:
      return None
    records = tuple(EpisodeRecord(**{**record, "cameras": tuple(record["cameras"])})
                    for record in cached["records"])
    report = validate.ValidationReport.from_json({**cached["report"], "dataset": builder_dir})
  except (OSError, ValueError, KeyError, TypeError):
    return None  # absent, unreadable or of another format: rebuilt
  statistics = report.statistics
  if statistics is not None and statistics.clipping_for(action_bounds) is None:
    return None
  return DatasetIndex(builder_dir, image_size, records, report)


def _write_cache(index_path: str, fingerprint: dict, index: DatasetIndex) -> bool:
  """Write atomically (temporary file + rename); an unwritable location only logs a warning
  (and gives False)."""
  content = {"fingerprint": fingerprint,
             "records": [dataclasses.asdict(record) for record in index.records],
             "report": index.report.to_json()}
  temporary = f"{index_path}.tmp-{os.getpid()}"
  try:
    os.makedirs(os.path.dirname(os.path.abspath(index_path)), exist_ok=True)
    with open(temporary, "w") as file:
      json.dump(content, file)
    os.replace(temporary, index_path)
  except OSError as error:
    logging.warning("could not cache the metadata index at %s (%s); pass index_path to cache it "
                    "elsewhere", index_path, error)
    return False
  return True
