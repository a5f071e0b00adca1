"""PTR transition labelling, shared by the tf.data pipeline and the in-memory dataset (numpy only).

An episode of T steps holds o_0..o_{T-1} and a real action a_t at every step; bridge stores no
observation after the last action. Transition t is (o_t, a_t, r_t, o_{t+1}, mask_t) with
  r_t    = reward_scale * 1[t >= T - reward_steps] + reward_shift   (paper App. E: last n = 3 steps)
  mask_t = 0 on those last `reward_steps` steps (terminal: no bootstrap), 1 elsewhere;
  o_{t+1} = the next stored frame, except at the final step t = T-1, where no o_T exists and the
    final-step rule repeats the current frame: s' = s. Its mask is 0, so the Bellman target never
    reads that s'.
A truncated episode (the recording stops before the episode ended: no step has is_last) has no
success to reward: every r_t = reward_shift and every mask_t = 1. Its final step keeps s' = s
with mask 1, so the target bootstraps from the same state, the usual estimate for a time-limit
cut (the successor was never recorded). `EpisodeFilter(drop_truncated=True)` leaves such
episodes out instead.
Both loaders call `label_episode` on every episode, so their labels agree by construction.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from PIL import Image

from ptr_jax.data.episode import CAMERA_KEYS
from ptr_jax.types import ActionBounds


@dataclasses.dataclass(frozen=True)
class TransitionConfig:
  """How episodes become `Batch` rows.

  camera: which bridge camera feeds the networks ("image_0" = the fixed over-the-shoulder view).
  image_size: output frames are (image_size, image_size, 3); 128 for bridge, 64 for the sim.
  reward_steps: the last n steps of each episode are rewarded and terminal (paper: n = 3).
  reward_scale, reward_shift: r' = reward_scale * r + reward_shift. The defaults are the authors'
    runs (11 r - 1, rewards in {-1, +10}); the paper's Table 8 states scale 10, shift -1.
  action_bounds: raw action bounds mapped to [-1, 1] (then clipped); WidowX by default.
  """

  camera: str = "image_0"
  image_size: int = 128
  reward_steps: int = 3
  reward_scale: float = 11.0
  reward_shift: float = -1.0
  action_bounds: ActionBounds = ActionBounds()

  def __post_init__(self):
    if self.camera not in CAMERA_KEYS:
      raise ValueError(f"TransitionConfig: camera must be one of {CAMERA_KEYS}, got "
                       f"{self.camera!r}")
    if self.image_size <= 0:
      raise ValueError(f"TransitionConfig: image_size must be positive, got {self.image_size}")
    if self.reward_steps < 1:
      raise ValueError(f"TransitionConfig: reward_steps must be >= 1, got {self.reward_steps}")


@dataclasses.dataclass(frozen=True)
class EpisodeLabels:
  """Per-step labels of one episode of T steps.

  actions:    (T, A) float32 rescaled to [-1, 1] and clipped
  rewards:    (T,) float32
  masks:      (T,) float32, 0 on terminal steps
  next_steps: (T,) int64, the step whose observation is s' (t + 1, or T - 1 at the final step)
  """

  actions: np.ndarray
  rewards: np.ndarray
  masks: np.ndarray
  next_steps: np.ndarray


def label_episode(raw_actions: np.ndarray, config: TransitionConfig,
                  truncated: bool = False) -> EpisodeLabels:
  """Labels for an episode whose raw actions are (T, A); see the module docstring for the rules
  (truncated: the episode has no is_last step)."""
  raw_actions = np.asarray(raw_actions, np.float32)
  if raw_actions.ndim != 2 or raw_actions.shape[0] == 0:
    raise ValueError(f"label_episode: expected (T >= 1, A) actions, got shape {raw_actions.shape}")
  if raw_actions.shape[1] != config.action_bounds.dims:
    raise ValueError(f"label_episode: actions have {raw_actions.shape[1]} dims, the action bounds "
                     f"have {config.action_bounds.dims}")
  length = raw_actions.shape[0]
  steps = np.arange(length)
  success = (steps >= length - config.reward_steps) & (not truncated)
  success = success.astype(np.float32)
  return EpisodeLabels(
      actions=config.action_bounds.normalize(raw_actions),
      rewards=(config.reward_scale * success + config.reward_shift).astype(np.float32),
      masks=(1.0 - success).astype(np.float32),
      next_steps=np.minimum(steps + 1, length - 1).astype(np.int64))


def resize_frames(frames: np.ndarray, image_size: int) -> np.ndarray:
  """(T, H, W, 3) uint8 -> (T, image_size, image_size, 3) uint8.

  Area resampling, as `tf.image.resize(method="area")` in the tf.data path, so both loaders agree
  (exactly for integer down-scaling factors, which average pixel blocks; PIL's box filter
  otherwise).
  """
  frames = np.asarray(frames)
  if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
    raise ValueError(f"resize_frames: expected (T, H, W, 3) uint8, got {frames.shape} "
                     f"{frames.dtype}")
  length, height, width, _ = frames.shape
  if (height, width) == (image_size, image_size):
    return frames
  if height % image_size == 0 and width % image_size == 0:
    block_h, block_w = height // image_size, width // image_size
    blocks = frames.reshape(length, image_size, block_h, image_size, block_w, 3)
    return np.round(blocks.mean(axis=(2, 4), dtype=np.float32)).astype(np.uint8)
  return np.stack([np.asarray(Image.fromarray(frame).resize((image_size, image_size),
                                                            Image.Resampling.BOX))
                   for frame in frames])
