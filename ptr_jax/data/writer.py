"""Writing `Episode`s as a TFDS/RLDS dataset in exactly the bridge_dataset 1.0.0 layout.

Per step, as bridge stores them: reward = 1 at the last step only, discount = 1, is_first at the
first step, is_last = is_terminal at the last step, language_instruction and a 512-d
language_embedding (zeros unless an embedding function is given: bridge's comes from a sentence
encoder we do not ship). Cameras an episode lacks are all-zero frames; has_image_0..3 are False,
as in the published data. A truncated `Episode` is written with no is_last / is_terminal step
and no reward, as a recording cut before its end. Episodes go to the TFDS split named by their
file_path ("train" or "val"), stored in the order given.

The dataset is built in a temporary folder under data_dir and renamed into place, so a failure
never leaves a half-written dataset where a reader would find it. Records are serialised with
the TFDS features and written as TFRecord shards plus TFDS metadata (`tfds.folder_dataset`),
which `tfds.builder_from_directory` reads like any prepared dataset.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from typing import Callable, Iterable

import numpy as np

from ptr_jax.data import layout as layout_lib
from ptr_jax.data import metadata, rlds_io
from ptr_jax.data.episode import ACTION_DIMS, CAMERA_KEYS, STATE_DIMS, Episode
from ptr_jax.data.labels import resize_frames

SHARD_TEMPLATE = "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"
SHARD_BYTES = 128 * 2**20


def write_rlds_dataset(episodes: Iterable[Episode], data_dir: str, name: str, *,
                       image_size: int = layout_lib.BRIDGE_IMAGE_SIZE, version: str = "1.0.0",
                       language_embedding_fn: Callable[[str], np.ndarray] | None = None,
                       overwrite: bool = False) -> str:
  """Write episodes to data_dir/name/version in the bridge layout; returns that builder directory.

  Frames of another size than image_size are area-resampled to (image_size, image_size, 3).
  language_embedding_fn: instruction -> (512,) float32; zeros when None.
  overwrite: replace an existing dataset of the same name and version (else FileExistsError).
  Raises ValueError for episodes that do not fit the layout (and writes nothing).
  """
  episodes = list(episodes)
  if not episodes:
    raise ValueError(f"write_rlds_dataset({name!r}): no episodes to write")
  ids = [episode.episode_id for episode in episodes]
  if len(set(ids)) != len(ids):
    raise ValueError(f"write_rlds_dataset({name!r}): episode_id values must be unique")
  examples_by_split: dict[str, list] = {}
  for episode in episodes:
    split = metadata.parse_file_path(episode.file_path).split
    example = episode_example(episode, image_size, language_embedding_fn)
    examples_by_split.setdefault(split, []).append((episode.episode_id, example))

  return write_examples(examples_by_split, layout_lib.expected_layout(image_size), data_dir, name,
                        version=version, overwrite=overwrite)


def write_examples(examples_by_split: dict[str, list[tuple[int, dict]]],
                   layout: dict[str, layout_lib.FeatureSpec], data_dir: str, name: str, *,
                   version: str = "1.0.0", overwrite: bool = False) -> str:
  """Write nested example dicts with the TFDS features of `layout`; the primitive under
  `write_rlds_dataset`, also used to make deliberately off-layout datasets in tests.

  examples_by_split: split name -> [(key, {"steps": {...}, "episode_metadata": {...}})].
  Returns the builder directory data_dir/name/version. Atomic: built in a temporary folder under
  data_dir (so on the same file system) and renamed into place; an existing dataset is replaced
  only once the new one is complete, and restored if the final rename fails.
  """
  tf, tfds = rlds_io.import_tf()
  final_dir = os.path.join(data_dir, name, version)
  if os.path.exists(final_dir) and not overwrite:
    raise FileExistsError(f"write_rlds_dataset: {final_dir} exists (pass overwrite=True)")
  os.makedirs(data_dir, exist_ok=True)
  staging = tempfile.mkdtemp(prefix=f".{name}-{version}-writing-", dir=data_dir)
  try:
    features = rlds_io.tfds_features(layout)
    split_infos = [_write_split(tf, tfds, features, staging, name, split, examples)
                   for split, examples in sorted(examples_by_split.items())]
    tfds.folder_dataset.write_metadata(
        data_dir=staging, features=features, split_infos=split_infos, version=version,
        check_data=False, filename_template=SHARD_TEMPLATE,
        description="PTR dataset in the bridge_dataset 1.0.0 RLDS layout (ptr_jax.data.writer)")
    os.makedirs(os.path.dirname(final_dir), exist_ok=True)
    replaced = None
    if os.path.exists(final_dir):
      replaced = staging + "-replaced"
      os.rename(final_dir, replaced)
    try:
      os.rename(staging, final_dir)
    except OSError:
      if replaced:
        os.rename(replaced, final_dir)
      raise
    if replaced:
      shutil.rmtree(replaced)
  finally:
    shutil.rmtree(staging, ignore_errors=True)
  return final_dir


def _write_split(tf, tfds, features, directory: str, name: str, split: str,
                 examples: list[tuple[int, dict]]):
  """Serialise one split into TFRecord shards of about SHARD_BYTES; returns its SplitInfo."""
  shards: list[list[bytes]] = [[]]
  shard_bytes = 0
  for _, example in examples:
    record = features.serialize_example(example)
    if shards[-1] and shard_bytes + len(record) > SHARD_BYTES:
      shards.append([])
      shard_bytes = 0
    shards[-1].append(record)
    shard_bytes += len(record)
  template = tfds.core.ShardedFileTemplate(data_dir=directory, template=SHARD_TEMPLATE,
                                           dataset_name=name, split=split,
                                           filetype_suffix="tfrecord")
  for index, records in enumerate(shards):
    path = template.sharded_filepath(shard_index=index, num_shards=len(shards))
    with tf.io.TFRecordWriter(os.fspath(path)) as file:
      for record in records:
        file.write(record)
  return tfds.core.SplitInfo(name=split, shard_lengths=[len(records) for records in shards],
                             num_bytes=sum(len(record) for records in shards for record in records),
                             filename_template=template)


def episode_example(episode: Episode, image_size: int,
                    language_embedding_fn: Callable[[str], np.ndarray] | None = None) -> dict:
  """One episode as the nested {"steps": ..., "episode_metadata": ...} dict that the bridge TFDS
  features serialise (frames resized to image_size, absent cameras as zeros)."""
  where = f"episode {episode.episode_id} ({episode.file_path})"
  length = len(episode)
  states = np.asarray(episode.states, np.float32)
  actions = np.asarray(episode.actions, np.float32)
  if length < 1:
    raise ValueError(f"{where}: has no steps")
  if actions.shape != (length, ACTION_DIMS) or states.shape != (length, STATE_DIMS):
    raise ValueError(f"{where}: expected actions ({length}, {ACTION_DIMS}) and states "
                     f"({length}, {STATE_DIMS}), got {actions.shape} and {states.shape}")
  observation = {"state": states}
  for camera in CAMERA_KEYS:
    if camera in episode.images:
      frames = np.asarray(episode.images[camera])
      if frames.ndim != 4 or frames.shape[0] != length or frames.shape[-1] != 3 \
          or frames.dtype != np.uint8:
        raise ValueError(f"{where}: {camera} must be ({length}, H, W, 3) uint8, got "
                         f"{frames.shape} {frames.dtype}")
      observation[camera] = resize_frames(frames, image_size)
    else:
      observation[camera] = np.zeros((length, image_size, image_size, 3), np.uint8)
  if language_embedding_fn is None:
    embedding = np.zeros(layout_lib.LANGUAGE_EMBEDDING_DIMS, np.float32)
  else:
    embedding = np.asarray(language_embedding_fn(episode.language_instruction), np.float32)
    if embedding.shape != (layout_lib.LANGUAGE_EMBEDDING_DIMS,):
      raise ValueError(f"{where}: language_embedding_fn returned shape {embedding.shape}, "
                       f"expected ({layout_lib.LANGUAGE_EMBEDDING_DIMS},)")
  # A truncated episode is stored as bridge stores a cut recording: no step is last or terminal.
  last = (np.arange(length) == length - 1) & (not episode.truncated)
  steps = {
      "observation": observation,
      "action": actions,
      "reward": last.astype(np.float32),
      "discount": np.ones(length, np.float32),
      "is_first": np.arange(length) == 0,
      "is_last": last,
      "is_terminal": last,
      "language_instruction": [episode.language_instruction] * length,
      "language_embedding": np.repeat(embedding[None], length, axis=0),
  }
  episode_metadata = {"file_path": episode.file_path, "episode_id": np.int32(episode.episode_id),
                      "has_language": bool(episode.language_instruction)}
  episode_metadata.update({f"has_{camera}": False for camera in CAMERA_KEYS})
  return {"steps": steps, "episode_metadata": episode_metadata}
