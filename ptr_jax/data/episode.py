"""One demonstration in memory, in the units of the bridge RLDS layout (no jax here).

The simulator produces `Episode`s; `ptr_jax.data` writes them to disk in the bridge layout or turns
them into PTR transitions directly. Every step holds a real action; bridge stores no observation
after the last action, and neither does an `Episode`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ptr_jax.data import metadata

CAMERA_KEYS = ("image_0", "image_1", "image_2", "image_3")
STATE_DIMS = 7
ACTION_DIMS = 7


@dataclasses.dataclass
class Episode:
  """A demonstration of T steps.

  images: camera key ("image_0".."image_3") -> (T, H, W, 3) uint8. Cameras that a robot does not
    have are simply left out; the writer stores them as all-zero frames, as bridge does.
  states: (T, 7) float32, EEF xyz, roll/pitch/yaw, gripper opening.
  actions: (T, 7) float32 in raw robot units (delta xyz [m], delta rpy [rad], gripper 1 = open).
  language_instruction: the task in words ("" is allowed: bridge has empty instructions).
  file_path: source path in one of bridge's layouts (`metadata.LAYOUTS`); see `make_file_path`.
  episode_id: integer id, unique within a dataset.
  truncated: the recording stops before the episode ended (bridge: no step has is_last, as in
    samples cut for testing). Its last steps are then neither rewarded nor terminal
    (`labels.label_episode`), and `EpisodeFilter(drop_truncated=True)` leaves it out.
  """

  images: dict[str, np.ndarray]
  states: np.ndarray
  actions: np.ndarray
  language_instruction: str
  file_path: str
  episode_id: int
  truncated: bool = False

  def __post_init__(self):
    if not self.images:
      raise ValueError(f"episode {self.file_path!r}: no camera images")
    unknown = set(self.images) - set(CAMERA_KEYS)
    if unknown:
      raise ValueError(f"episode {self.file_path!r}: unknown camera keys {sorted(unknown)}")

  def __len__(self) -> int:
    return int(self.actions.shape[0])


def make_file_path(collection: str, scene: str, task: str, run: str | None = "00",
                   split: str = "train", root: str = "/sim/bridge_data/numpy_256") -> str:
  """A synthetic source path in one of bridge's layouts (see `metadata.LAYOUTS`).

  v2 (run given): <root>/<collection>/<scene>/<task>/<run>/<split>/out.npy, as in
    ".../numpy_256/bridge_data_v2/datacol2_toykitchen7/drawer_pnp/01/train/out.npy".
  v1 (collection "bridge_data_v1/<institution>", run None): <root>/<collection>/<scene>/<task>/
    <split>/out.npy, as in ".../numpy_256/bridge_data_v1/berkeley/toykitchen1/put_corn/train/...".
  The path is parsed back before it is returned, so every path made here is one the index reads.
  """
  collection_segments = collection.split("/")
  for name, value in (("scene", scene), ("task", task), ("split", split),
                      *(("collection", segment) for segment in collection_segments),
                      *((("run", run),) if run is not None else ())):
    if not value or "/" in value:
      raise ValueError(f"make_file_path: {name} must be a non-empty path segment, got {value!r}")
  v1 = collection_segments[0] == metadata.V1_COLLECTION
  if v1 != (run is None) or len(collection_segments) != (2 if v1 else 1):
    raise ValueError(f"make_file_path: collection {collection!r} with run {run!r} is in no known "
                     f"layout: {metadata.LAYOUTS}")
  folders = [collection, scene, task] + ([] if run is None else [run]) + [split]
  path = "/".join([root.rstrip("/"), *folders, "out.npy"])
  metadata.parse_file_path(path)
  return path
