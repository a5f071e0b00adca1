"""Reward/terminal labels on the last 3 steps, the final-step rule, action rescaling, resizing."""

import numpy as np
import pytest

from ptr_jax.data import TransitionConfig, label_episode, resize_frames
from ptr_jax.types import ActionBounds


def test_last_three_steps_rewarded_and_terminal():
  config = TransitionConfig(reward_steps=3, reward_scale=11.0, reward_shift=-1.0)
  labels = label_episode(np.zeros((6, 7), np.float32), config)
  np.testing.assert_array_equal(labels.rewards, [-1, -1, -1, 10, 10, 10])
  np.testing.assert_array_equal(labels.masks, [1, 1, 1, 0, 0, 0])
  assert labels.rewards.dtype == labels.masks.dtype == np.float32


def test_final_step_rule_repeats_the_last_observation():
  labels = label_episode(np.zeros((5, 7), np.float32), TransitionConfig())
  np.testing.assert_array_equal(labels.next_steps, [1, 2, 3, 4, 4])
  assert labels.masks[-1] == 0


def test_truncated_episode_has_no_reward_and_no_terminal():
  """A recording cut before its end (no is_last) never reached the goal: its last steps are
  neither successes nor terminal; the final step bootstraps from s' = s."""
  config = TransitionConfig(reward_steps=3, reward_scale=11.0, reward_shift=-1.0)
  labels = label_episode(np.zeros((5, 7), np.float32), config, truncated=True)
  np.testing.assert_array_equal(labels.rewards, [-1, -1, -1, -1, -1])
  np.testing.assert_array_equal(labels.masks, [1, 1, 1, 1, 1])
  np.testing.assert_array_equal(labels.next_steps, [1, 2, 3, 4, 4])


@pytest.mark.parametrize("scale, shift", [(1.0, 0.0), (10.0, -1.0)])
def test_reward_scale_and_shift(scale, shift):
  labels = label_episode(np.zeros((4, 7), np.float32),
                         TransitionConfig(reward_steps=1, reward_scale=scale, reward_shift=shift))
  np.testing.assert_allclose(labels.rewards, [shift, shift, shift, scale + shift])


def test_short_episodes_are_all_terminal():
  labels = label_episode(np.zeros((2, 7), np.float32), TransitionConfig(reward_steps=3))
  np.testing.assert_array_equal(labels.masks, [0, 0])
  np.testing.assert_array_equal(labels.next_steps, [1, 1])


def test_actions_rescaled_and_clipped():
  raw = np.array([[0.05, -0.05, 0.0, 0.25, -0.125, 0.5, 1.0],
                  [0.1, -0.1, 0.025, -0.25, 0.125, -0.5, 0.0]], np.float32)
  labels = label_episode(raw, TransitionConfig(action_bounds=ActionBounds()))
  np.testing.assert_allclose(labels.actions, [[1, -1, 0, 1, -0.5, 1, 1],
                                              [1, -1, 0.5, -1, 0.5, -1, -1]], atol=1e-6)


def test_label_episode_rejects_bad_actions():
  with pytest.raises(ValueError, match=r"\(T >= 1, A\)"):
    label_episode(np.zeros((0, 7)), TransitionConfig())
  with pytest.raises(ValueError, match="6 dims"):
    label_episode(np.zeros((3, 6)), TransitionConfig())


def test_resize_frames_area_average():
  frames = np.zeros((1, 4, 4, 3), np.uint8)
  frames[0, :2, :2] = 200
  frames[0, :2, 2:] = 101
  resized = resize_frames(frames, 2)
  assert resized.shape == (1, 2, 2, 3) and resized.dtype == np.uint8
  np.testing.assert_array_equal(resized[0, :, :, 0], [[200, 101], [0, 0]])
  assert resize_frames(frames, 4) is frames
  assert resize_frames(np.zeros((2, 6, 6, 3), np.uint8), 4).shape == (2, 4, 4, 3)


def test_transition_config_validation():
  with pytest.raises(ValueError, match="camera"):
    TransitionConfig(camera="wrist")
  with pytest.raises(ValueError, match="reward_steps"):
    TransitionConfig(reward_steps=0)
