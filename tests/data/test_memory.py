"""The TF-free in-memory dataset: layout of rows, the final-step rule, splits, errors, resuming."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from tests.data.toy_bridge import make_episode
from ptr_jax.data import DataValidationError, InMemoryDataset, TaskVocabulary, TransitionConfig

CONFIG = TransitionConfig(image_size=16)
REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="module")
def memory(episodes):
  return InMemoryDataset.from_episodes(episodes, config=CONFIG)


def test_rows_and_shapes(memory, episodes):
  total = sum(len(episode) for episode in episodes)
  assert memory.num_transitions == total and memory.num_episodes == len(episodes)
  assert memory.images.shape == (total, 16, 16, 3) and memory.images.dtype == np.uint8
  assert memory.vocab.names == ("open drawer", "open the drawer", "put carrot on plate",
                                "put the spoon in the pot")
  np.testing.assert_array_equal(memory.episode_starts[-1], total)
  first = memory.rows(np.arange(len(episodes[0])))
  np.testing.assert_array_equal(first.states, episodes[0].states)
  np.testing.assert_array_equal(first.tasks.argmax(axis=1),
                                memory.vocab.id("put the spoon in the pot"))


def test_next_rows_and_final_step_rule(memory):
  for start, stop in zip(memory.episode_starts[:-1], memory.episode_starts[1:]):
    np.testing.assert_array_equal(memory.next_rows[start:stop - 1], np.arange(start + 1, stop))
    assert memory.next_rows[stop - 1] == stop - 1
    np.testing.assert_array_equal(memory.masks[stop - 3:stop], 0)
    np.testing.assert_array_equal(memory.rewards[stop - 3:stop], 10)
  batch = memory.rows(np.arange(memory.num_transitions))
  np.testing.assert_array_equal(batch.next_images, memory.images[memory.next_rows])


def test_trajectories_in_time_order(memory, episodes):
  trajectories = memory.trajectories()
  assert [len(t.rewards) for t in trajectories] == [len(e) for e in episodes]
  for trajectory in trajectories:
    np.testing.assert_array_equal(trajectory.states[:, 1], np.arange(len(trajectory.rewards)))


def test_split_by_episode_and_subset(memory):
  train, val = memory.split(0.3, seed=0)
  assert set(train.episode_keys).isdisjoint(val.episode_keys)
  assert set(train.episode_keys) | set(val.episode_keys) == set(memory.episode_keys)
  assert val.num_episodes == 3
  assert memory.split(0.3, seed=0)[1].episode_keys == val.episode_keys
  for subset in (train, val):
    for trajectory in subset.trajectories():
      episode_id = trajectory.states[0, 0]
      np.testing.assert_array_equal(trajectory.states[:, 0], episode_id)
      # s' stays inside the episode after rows moved
      np.testing.assert_array_equal(trajectory.next_states[:-1], trajectory.states[1:])
      np.testing.assert_array_equal(trajectory.next_states[-1], trajectory.states[-1])


def test_sampler_resumes_exactly(memory):
  sampler = memory.sampler(seed=7)
  sampler.sample(5)
  state = json.loads(json.dumps(sampler.get_state()))
  expected = sampler.sample(9).states
  restored = memory.sampler(seed=123)
  restored.set_state(state)
  np.testing.assert_array_equal(restored.sample(9).states, expected)


def test_refuses_bad_episodes(episodes):
  one_step = make_episode(50, "sim", "kitchen", "pick", "pick", 1)
  with pytest.raises(DataValidationError, match="episode_id 50.*one-step"):
    InMemoryDataset.from_episodes([episodes[0], one_step])
  not_finite = make_episode(51, "sim", "kitchen", "pick", "pick", 3)
  not_finite.actions[2, 1] = np.nan
  with pytest.raises(DataValidationError, match=r"episode_id 51\) step 2: non-finite action"):
    InMemoryDataset.from_episodes([not_finite])
  six_dims = make_episode(53, "sim", "kitchen", "pick", "pick", 3)
  six_dims.actions = six_dims.actions[:, :6]
  with pytest.raises(DataValidationError, match=r"action has shape \(3, 6\), expected \(3, 7\)"):
    InMemoryDataset.from_episodes([six_dims])
  integer_states = make_episode(54, "sim", "kitchen", "pick", "pick", 3)
  integer_states.states = integer_states.states.astype(np.int64)
  with pytest.raises(DataValidationError, match="state has dtype int64, expected float32"):
    InMemoryDataset.from_episodes([integer_states])
  wrist_only = make_episode(52, "sim", "kitchen", "pick", "pick", 3, cameras=("image_2",))
  with pytest.raises(DataValidationError, match="no image_0 frames"):
    InMemoryDataset.from_episodes([wrist_only])
  small = make_episode(55, "sim", "kitchen", "pick", "pick", 3, image_size=8)
  with pytest.raises(DataValidationError, match="frames of 8x8, smaller than image_size 16"):
    InMemoryDataset.from_episodes([small], config=CONFIG)
  with pytest.raises(ValueError, match="unknown task 'open drawer'"):
    InMemoryDataset.from_episodes([episodes[2]], vocab=TaskVocabulary(("pick",)), config=CONFIG)


def test_large_actions_are_clipped_not_refused():
  """Real robots record actions beyond the nominal bounds: they are data, clipped to [-1, 1]."""
  wide = make_episode(55, "sim", "kitchen", "pick", "pick", 3)
  wide.actions[2, 1] = 0.3  # WidowX: +-0.05 m
  dataset = InMemoryDataset.from_episodes([wide], config=CONFIG)
  assert dataset.actions[2, 1] == 1.0


def test_truncated_episodes_are_labelled_as_such():
  complete = make_episode(56, "sim", "kitchen", "pick", "pick", 4)
  truncated = make_episode(57, "sim", "kitchen", "pick", "pick", 4, truncated=True)
  dataset = InMemoryDataset.from_episodes([complete, truncated],
                                          config=TransitionConfig(image_size=16, reward_steps=2))
  np.testing.assert_array_equal(dataset.rewards, [-1, -1, 10, 10, -1, -1, -1, -1])
  np.testing.assert_array_equal(dataset.masks, [1, 1, 0, 0, 1, 1, 1, 1])
  np.testing.assert_array_equal(dataset.next_rows, [1, 2, 3, 3, 5, 6, 7, 7])


def test_imports_neither_tensorflow_nor_jax():
  script = """
import sys
sys.path.insert(0, "tests/data")
from tests.data.toy_bridge import make_episode
from ptr_jax.data import BatchMixer, InMemoryDataset, MixingSchedule, TransitionConfig
dataset = InMemoryDataset.from_episodes(
    [make_episode(i, "sim", "kitchen", "pick", "pick", 5) for i in range(3)],
    config=TransitionConfig(image_size=16))
mixer = BatchMixer(dataset.sampler(0), dataset.sampler(1), MixingSchedule.joint(0.5), 8,
                   dataset.vocab)
batch, metrics = mixer.next()
assert batch.images.shape == (8, 16, 16, 3), batch.images.shape
heavy = sorted(name for name in sys.modules if name.split(".")[0] in ("tensorflow", "jax"))
assert not heavy, heavy
print("ok")
"""
  result = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, capture_output=True,
                          text=True, env={**os.environ, "PYTHONPATH": REPO_ROOT}, timeout=120)
  assert result.returncode == 0 and result.stdout.strip() == "ok", result.stderr[-3000:]
