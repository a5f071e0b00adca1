"""The evaluation interface the trainer calls: shapes, results, videos, errors, contact sheet."""

import os

import numpy as np
import pytest
from PIL import Image

import envs
from envs.demonstrator import PickPlaceDemonstrator
from ptr_jax.types import ActionBounds

SUITE = "pick_place"


def test_evaluate_a_policy_and_write_videos(tmp_path):
  task = envs.suites.get_suite(SUITE).target_tasks[0]
  seen = []

  def still_policy(images, states):
    seen.append((images.shape, images.dtype, states.shape, states.dtype))
    actions = np.zeros((states.shape[0], 7), np.float32)
    actions[:, 6] = 1.0   # normalised: gripper fully open, no motion
    return actions

  result = envs.evaluate(still_policy, suite=SUITE, task=task, num_episodes=3, seed=0,
                         batch_size=2, max_steps=4, video_dir=str(tmp_path), num_videos=2)
  side = envs.scene.DEFAULT_IMAGE_SIZE   # the frames the table's policies see
  assert seen[0] == ((2, side, side, 3), np.uint8, (2, 7), np.float32)
  assert len(seen) == 2 * 4          # two batches (the last one padded) of four steps
  assert result.num_episodes == 3 and result.success_rate == 0.0
  np.testing.assert_array_equal(result.returns, 0.0)
  np.testing.assert_array_equal(result.first_success_step, -1)
  assert np.isnan(result.first_close_offset).all()   # the gripper never closed
  assert np.isnan(result.first_close_height).all() and not result.lifted.any()
  assert result.placed.shape == (3, 1) and not result.placed.any()   # one move per episode
  assert result.to_dict()["placed_rates"] == [0.0]
  assert result.to_dict()["success_steps"] == []
  assert result.to_dict()["median_first_close_offset"] is None
  assert result.to_dict()["median_first_close_height"] is None
  np.testing.assert_array_equal(result.first_close_step, -1)
  assert result.to_dict()["median_first_close_step"] is None
  assert result.to_dict()["lift_rate"] == 0.0
  assert result.to_dict()["episodes"][2] == {
      "success": False, "success_step": -1, "close_step": -1, "close_offset": None,
      "close_height": None, "lifted": False,
      "swapped": False}
  low, high = result.interval
  assert low == 0.0 and 0.4 < high < 0.75
  assert len(result.video_paths) == 2 and all(os.path.getsize(p) > 0 for p in result.video_paths)
  assert result.to_dict()["ci95_high"] == high


def test_a_gripper_closed_at_the_start_closes_high_above_the_object():
  task = envs.suites.get_suite(SUITE).target_tasks[0]

  def closing_policy(images, states):
    actions = np.zeros((states.shape[0], 7), np.float32)
    actions[:, 6] = -1.0   # normalised: close, no motion
    return actions

  result = envs.evaluate(closing_policy, suite=SUITE, task=task, num_episodes=2, seed=0,
                         image_size=None, max_steps=2, progress=False)
  # The arm starts 0.09-0.15 m above the table, away from the objects, and lifts nothing.
  assert np.all(result.first_close_height > 0.06) and np.all(result.first_close_offset > 0.02)
  assert result.lift_rate == 0.0 and result.closed_fraction == 1.0
  assert result.median_first_close_height == pytest.approx(np.median(result.first_close_height))
  np.testing.assert_array_equal(result.first_close_step, 0)   # closed at its first action
  assert result.to_dict()["median_first_close_step"] == 0.0
  first = result.to_dict()["episodes"][0]
  assert first["close_step"] == 0 and first["close_height"] == pytest.approx(
      result.first_close_height[0], abs=1e-4)


def test_rollouts_do_not_depend_on_the_batch_size():
  task = envs.suites.get_suite(SUITE).target_tasks[0]

  def recorded(batch_size):
    calls = []

    def moving_policy(images, states):   # deterministic, depends on what it sees
      calls.append(images.copy())
      phase = states.sum(axis=1, keepdims=True) + images.mean(axis=(1, 2, 3))[:, None] / 255
      return np.tanh(np.sin(phase + np.arange(7)))

    envs.evaluate(moving_policy, suite=SUITE, task=task, num_episodes=3, seed=0,
                  batch_size=batch_size, max_steps=3)
    return calls

  together, split = recorded(3), recorded(2)
  assert len(together) == 3 and len(split) == 6     # one batch vs two batches of 3 steps
  for step in range(3):
    np.testing.assert_array_equal(together[step][:2], split[step][:2])
    np.testing.assert_array_equal(together[step][2], split[3 + step][0])
  assert not np.array_equal(together[0], together[2])  # the policy moved the arm


def test_demonstrator_solves_the_evaluation_task():
  task = envs.suites.get_suite(SUITE).target_tasks[0]
  result = envs.evaluate_demonstrator(suite=SUITE, task=task, num_episodes=2, seed=0)
  np.testing.assert_array_equal(result.successes, True)
  assert np.all(result.returns > 0) and np.all(result.first_success_step > 10)
  # It closes the gripper with its EEF within CLOSE_DISTANCE (1.5 cm) of the grasp point (the
  # object's centre, or just above a low one) despite its action noise, and lifts the object.
  assert np.all(result.first_close_offset < 0.015)
  assert np.all(np.abs(result.first_close_height) < 0.02)
  # ... after its approach: well into the episode, before the first success.
  assert np.all(result.first_close_step > 5)
  assert np.all(result.first_close_step < result.first_success_step)
  assert result.to_dict()["closed_fraction"] == 1.0 and result.lift_rate == 1.0
  assert result.placed_rates == [1.0]
  assert result.to_dict()["success_steps"] == sorted(result.first_success_step.tolist())


def test_a_privileged_policy_reads_the_object_poses_without_rendering():
  suite = envs.suites.get_suite(SUITE)
  task = suite.target_tasks[0]
  setup = suite.setup(task)
  demos = [PickPlaceDemonstrator(setup, np.random.default_rng(i))
           for i in range(2)]
  bounds = ActionBounds()

  def scripted(images, states, object_poses):   # the demonstrator as a state-based policy
    assert images is None and object_poses.shape == (2, 2, 7)
    return bounds.normalize(np.stack([demo.act(states[i], object_poses[i], False)
                                      for i, demo in enumerate(demos)]))

  result = envs.evaluate(scripted, suite=SUITE, task=task, num_episodes=2, seed=0,
                         image_size=None, privileged=True, progress=False)
  np.testing.assert_array_equal(result.successes, True)
  assert np.all(result.first_close_offset < 0.015)


def test_bad_policies_and_tasks_raise():
  task = envs.suites.get_suite(SUITE).target_tasks[0]
  with pytest.raises(ValueError, match="shape"):
    envs.evaluate(lambda images, states: np.zeros((1, 6)), suite=SUITE, task=task,
                  num_episodes=1, seed=0, max_steps=1)
  with pytest.raises(ValueError, match="NaN"):
    envs.evaluate(lambda images, states: np.full((1, 7), np.nan), suite=SUITE, task=task,
                  num_episodes=1, seed=0, max_steps=1)
  with pytest.raises(ValueError, match="unknown task 'put the red mug in the sink'"):
    envs.evaluate(lambda images, states: np.zeros((1, 7)), suite=SUITE,
                  task="put the red mug in the sink", num_episodes=1, seed=0)
  with pytest.raises(ValueError, match=r"image size 48 is not served .* allowed: \[16, 32, 64"):
    envs.evaluate(lambda images, states: np.zeros((1, 7)), suite=SUITE, task=task,
                  num_episodes=1, seed=0, image_size=48)


def test_domain_contact_sheet(tmp_path):
  path = envs.domain_contact_sheet(str(tmp_path / "domains.png"), image_size=16, scale=2)
  with Image.open(path) as sheet:
    assert sheet.size == (4 * 32, 2 * (32 + 28))
