"""Types that cross the boundary between the data side and the learner.

Nothing here imports jax: `ptr_jax.data` builds these from numpy, and the agents consume them as
pytrees (a NamedTuple of arrays is a pytree without registration).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np


class Batch(NamedTuple):
  """One minibatch of PTR transitions (o_t, a_t, r_t, o_t+1, mask), batch-major.

  Shapes (B = batch size, H x W = image size, A = action dims, N = task vocabulary size):
    images:       (B, H, W, 3) uint8   camera frame at t (augmentation happens on device)
    states:       (B, 7) float32       proprioception at t (EEF xyz, roll/pitch/yaw, gripper)
    actions:      (B, A) float32       action at t, rescaled to [-1, 1] by `ActionBounds`
    rewards:      (B,) float32         scale * r + shift, r = 1 on the last n steps of an episode
    masks:        (B,) float32         0 where t is terminal (no bootstrap), else 1
    next_images:  (B, H, W, 3) uint8   frame at t+1 (the last step of an episode repeats o_t)
    next_states:  (B, 7) float32
    tasks:        (B, N) float32       one-hot task id
  """

  images: np.ndarray
  states: np.ndarray
  actions: np.ndarray
  rewards: np.ndarray
  masks: np.ndarray
  next_images: np.ndarray
  next_states: np.ndarray
  tasks: np.ndarray


@dataclasses.dataclass(frozen=True)
class ActionBounds:
  """Per-dimension bounds used to map raw robot actions to [-1, 1] and back.

  The defaults are the WidowX bounds used for bridge: +-0.05 m for the xyz deltas, +-0.25 rad
  for the roll/pitch/yaw deltas, and 0..1 for the gripper command (1 = open).
  """

  low: tuple[float, ...] = (-0.05, -0.05, -0.05, -0.25, -0.25, -0.25, 0.0)
  high: tuple[float, ...] = (0.05, 0.05, 0.05, 0.25, 0.25, 0.25, 1.0)

  def __post_init__(self):
    if len(self.low) != len(self.high):
      raise ValueError(f"ActionBounds: low has {len(self.low)} dims, high has {len(self.high)}")
    if any(h <= l for l, h in zip(self.low, self.high)):
      raise ValueError(f"ActionBounds: every high must exceed its low, got {self.low} / {self.high}")

  @property
  def dims(self) -> int:
    return len(self.low)

  def normalize(self, actions: np.ndarray) -> np.ndarray:
    """Raw actions -> [-1, 1], clipped."""
    low, high = np.asarray(self.low, np.float32), np.asarray(self.high, np.float32)
    scaled = 2.0 * (np.asarray(actions, np.float32) - low) / (high - low) - 1.0
    return np.clip(scaled, -1.0, 1.0).astype(np.float32)

  def unnormalize(self, actions: np.ndarray) -> np.ndarray:
    """[-1, 1] -> raw actions (inputs are clipped to [-1, 1] first)."""
    low, high = np.asarray(self.low, np.float32), np.asarray(self.high, np.float32)
    clipped = np.clip(np.asarray(actions, np.float32), -1.0, 1.0)
    return (low + (clipped + 1.0) * 0.5 * (high - low)).astype(np.float32)
