"""One demonstration in memory, in the units of the bridge RLDS layout (no jax here).

The simulator produces `Episode`s; `ptr_jax.data` writes them to disk in the bridge layout or turns
them into PTR transitions directly. Every step holds a real action; bridge stores no observation
after the last action, and neither does an `Episode`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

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
  file_path: source path in the bridge grammar, ".../numpy_256/<collection>/<scene>/<task>/<run>/
    <split>/..."; see `make_file_path`.
  episode_id: integer id, unique within a dataset.
  """

  images: dict[str, np.ndarray]
  states: np.ndarray
  actions: np.ndarray
  language_instruction: str
  file_path: str
  episode_id: int

  def __post_init__(self):
    if not self.images:
      raise ValueError(f"episode {self.file_path!r}: no camera images")
    unknown = set(self.images) - set(CAMERA_KEYS)
    if unknown:
      raise ValueError(f"episode {self.file_path!r}: unknown camera keys {sorted(unknown)}")

  def __len__(self) -> int:
    return int(self.actions.shape[0])


def make_file_path(collection: str, scene: str, task: str, run: str = "00",
                   split: str = "train", root: str = "/sim/bridge_data/numpy_256") -> str:
  """A synthetic source path in the bridge grammar: <root>/<collection>/<scene>/<task>/<run>/<split>.

  Bridge's `episode_metadata/file_path` values look like
  ".../numpy_256/bridge_data_v2/datacol2_toykitchen7/drawer_pnp/01/train/out.npy"; the metadata
  index parses the segments after "numpy_256/" (or "scripted_numpy_256/").
  """
  for name, value in (("collection", collection), ("scene", scene), ("task", task), ("run", run),
                      ("split", split)):
    if not value or "/" in value:
      raise ValueError(f"make_file_path: {name} must be a non-empty path segment, got {value!r}")
  return f"{root.rstrip('/')}/{collection}/{scene}/{task}/{run}/{split}/out.npy"
