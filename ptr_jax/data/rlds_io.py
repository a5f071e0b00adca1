"""TensorFlow-side helpers for RLDS datasets in the bridge layout.

TensorFlow is imported lazily, inside the functions (`import_tf`), never at module import, so the
TF-free in-memory path can import `ptr_jax.data` on the GPU machines, which have no TensorFlow.
`import_tf` also hides every GPU from TensorFlow before it touches a device, so tf.data never
claims accelerator memory that JAX needs.
"""

from __future__ import annotations

import os
from typing import Any, Sequence

from ptr_jax.data.episode import CAMERA_KEYS
from ptr_jax.data.layout import FeatureSpec

# Upper bound on the steps of one episode, used to turn an episode's nested steps dataset into
# one batch of tensors (bridge episodes have at most a few hundred steps).
MAX_EPISODE_STEPS = 1_000_000


def import_tf() -> tuple[Any, Any]:
  """(tensorflow, tensorflow_datasets), with TensorFlow's view of the GPUs emptied."""
  try:
    import tensorflow as tf
    import tensorflow_datasets as tfds
  except ImportError as error:
    raise ImportError("the RLDS/tf.data path needs tensorflow and tensorflow-datasets "
                      "(pip install -e '.[tf]'); the in-memory path "
                      "(InMemoryDataset.from_episodes) works without them") from error
  if tf.config.get_visible_devices("GPU"):
    tf.config.set_visible_devices([], "GPU")
  return tf, tfds


def builder_directory(data_dir: str, name: str, version: str | None = None) -> str:
  """The folder holding dataset_info.json: data_dir/name/version (the newest version if None)."""
  dataset_dir = os.path.join(data_dir, name)
  if version is None:
    def version_key(text):
      return tuple(int(part) for part in text.split(".") if part.isdigit())

    versions = sorted((entry for entry in os.listdir(dataset_dir)
                       if os.path.isfile(os.path.join(dataset_dir, entry, "dataset_info.json"))),
                      key=version_key) if os.path.isdir(dataset_dir) else []
    if not versions:
      if os.path.isdir(dataset_dir):
        found = sorted(os.listdir(dataset_dir))[:8] or "nothing"
        there = f"{dataset_dir} holds {found}, no version folder"
      else:
        there = f"{dataset_dir} {'is a file' if os.path.exists(dataset_dir) else 'does not exist'}"
      raise FileNotFoundError(f"no dataset {name!r} under {data_dir!r}: expected "
                              f"{dataset_dir}/<version>/dataset_info.json (e.g. version 1.0.0); "
                              f"{there}")
    version = versions[-1]
  directory = os.path.join(dataset_dir, version)
  if not os.path.isfile(os.path.join(directory, "dataset_info.json")):
    raise FileNotFoundError(f"no dataset {name!r} version {version} under {data_dir!r}: "
                            f"{directory}/dataset_info.json does not exist")
  return directory


def open_builder(builder_dir: str):
  """`tfds.builder_from_directory(builder_dir)`."""
  _, tfds = import_tf()
  return tfds.builder_from_directory(builder_dir)


def features_layout(features) -> dict[str, FeatureSpec]:
  """Flatten a TFDS FeaturesDict into {"steps/observation/image_0": FeatureSpec, ...}."""
  _, tfds = import_tf()
  layout = {}

  def visit(feature, path):
    if isinstance(feature, tfds.features.FeaturesDict):
      for key, child in feature.items():
        visit(child, f"{path}/{key}" if path else key)
    elif isinstance(feature, tfds.features.Dataset):
      visit(feature.feature, path)
    elif isinstance(feature, tfds.features.Image):
      layout[path] = FeatureSpec("image", tuple(feature.shape), _dtype_name(feature.np_dtype),
                                 feature.encoding_format or "png")
    elif isinstance(feature, tfds.features.Text):
      layout[path] = FeatureSpec("text", (), "string")
    elif isinstance(feature, tfds.features.Tensor):
      layout[path] = FeatureSpec("tensor", tuple(feature.shape), _dtype_name(feature.np_dtype))
    else:
      layout[path] = FeatureSpec(type(feature).__name__, tuple(feature.shape or ()),
                                 _dtype_name(feature.np_dtype))

  visit(features, "")
  return layout


def _dtype_name(dtype) -> str:
  import numpy as np
  return np.dtype(dtype).name


def tfds_features(layout: dict[str, FeatureSpec]):
  """The TFDS FeaturesDict (steps as an RLDS Dataset) of a flat layout; the inverse of
  features_layout."""
  _, tfds = import_tf()
  import numpy as np
  tree: dict = {}
  for path, spec in layout.items():
    node = tree
    *parents, leaf = path.split("/")
    for parent in parents:
      node = node.setdefault(parent, {})
    if spec.kind == "image":
      node[leaf] = tfds.features.Image(shape=spec.shape, dtype=np.dtype(spec.dtype),
                                       encoding_format=spec.encoding)
    elif spec.kind == "text":
      node[leaf] = tfds.features.Text()
    elif spec.kind == "tensor" and spec.shape == ():
      node[leaf] = tfds.features.Scalar(dtype=np.dtype(spec.dtype))
    elif spec.kind == "tensor":
      node[leaf] = tfds.features.Tensor(shape=spec.shape, dtype=np.dtype(spec.dtype))
    else:
      raise ValueError(f"tfds_features: unsupported feature kind {spec.kind!r} at {path}")

  def build(node, path):
    children = {key: build(child, f"{path}/{key}") if isinstance(child, dict) else child
                for key, child in node.items()}
    if path == "/steps":
      return tfds.features.Dataset(children)
    return tfds.features.FeaturesDict(children)

  return build(tree, "")


def episode_dataset(builder, splits: Sequence[str], *, num_threads: int, deterministic: bool,
                    seed: int):
  """tf.data.Dataset of whole episodes with every camera still JPEG-encoded.

  Each element is {"episode_metadata": {...}, "steps": {...}} where "steps" is the episode's
  nested steps dataset (not yet read into tensors); filter on the metadata first, then call
  `batch_steps` on the survivors.
  """
  decoders, read_config = _read_options(num_threads, seed)
  return builder.as_dataset(split="+".join(splits), decoders=decoders,
                            shuffle_files=not deterministic, read_config=read_config)


def episode_range_dataset(builder, split: str, start: int, stop: int, *, num_threads: int):
  """Episodes start..stop-1 of a split, in storage order, as `episode_dataset` yields them.

  With start/stop at shard boundaries (dataset_info's shard lengths) this reads exactly one
  TFRecord file, so the index can tell which file a read error came from.
  """
  _, tfds = import_tf()
  decoders, read_config = _read_options(num_threads, seed=0)
  instruction = tfds.core.ReadInstruction(split, from_=start, to=stop, unit="abs")
  return builder.as_dataset(split=instruction, decoders=decoders, shuffle_files=False,
                            read_config=read_config)


def _read_options(num_threads: int, seed: int):
  """(decoders that leave every camera JPEG-encoded, the ReadConfig of `num_threads`)."""
  _, tfds = import_tf()
  decoders = {"steps": {"observation": {camera: tfds.decode.SkipDecoding()
                                        for camera in CAMERA_KEYS}}}
  read_config = tfds.ReadConfig(
      shuffle_seed=seed,
      interleave_cycle_length=max(1, num_threads),
      num_parallel_calls_for_interleave_files=max(1, num_threads),
      num_parallel_calls_for_decode=max(1, num_threads),
      # Datasets written with shuffling disabled may still be read with shuffled files.
      enable_ordering_guard=False)
  return decoders, read_config


def episode_key(tf, metadata) -> Any:
  """The string "file_path#episode_id" identifying an episode (same as EpisodeRecord.key)."""
  return tf.strings.join([metadata["file_path"],
                          tf.strings.as_string(tf.cast(metadata["episode_id"], tf.int64))],
                         separator="#")


def batch_steps(tf, steps_dataset) -> dict:
  """An episode's nested steps dataset -> a dict of (T, ...) tensors; T = 0 for empty episodes."""
  batched = steps_dataset.batch(MAX_EPISODE_STEPS)
  empty = tf.nest.map_structure(
      lambda spec: tf.zeros([0] + spec.shape.as_list()[1:], spec.dtype), batched.element_spec)
  return batched.concatenate(tf.data.Dataset.from_tensors(empty)).take(1).get_single_element()


def decode_and_resize(tf, jpeg, image_size: int):
  """One JPEG string -> (image_size, image_size, 3) uint8: full decode, then area resize (the
  same resampling as `labels.resize_frames` for integer factors)."""
  frame = tf.io.decode_jpeg(jpeg, channels=3)
  resized = tf.image.resize(frame, (image_size, image_size), method="area")
  return tf.cast(tf.round(resized), tf.uint8)
