"""The device-resident in-memory dataset (jax on CPU here): same labels, exact mixing counts."""

import jax
import numpy as np
import pytest

from tests.data.toy_bridge import make_episode
from ptr_jax import device_data
from ptr_jax.data import InMemoryDataset, TaskVocabulary, TransitionConfig

CONFIG = TransitionConfig(image_size=8)


@pytest.fixture(scope="module")
def datasets():
  vocab = TaskVocabulary(("pick cube", "sort bins"))
  prior = InMemoryDataset.from_episodes(
      [make_episode(i, "sim", "kitchen", "t", "pick cube", 5, image_size=8) for i in range(3)],
      vocab=vocab, config=CONFIG)
  target = InMemoryDataset.from_episodes(
      [make_episode(10 + i, "sim", "kitchen", "t", "sort bins", 6, image_size=8) for i in range(2)],
      vocab=vocab, config=CONFIG)
  return vocab, prior, target


def test_device_samples_match_host_rows(datasets):
  vocab, prior, _ = datasets
  on_device = device_data.to_device(prior)
  sample = jax.jit(device_data.sample_device_batch, static_argnums=(2, 3))
  batch = jax.device_get(sample(on_device, jax.random.key(0), 32, vocab.size))
  rows = np.array([prior.episode_starts[int(e)] + int(s) for e, s in batch.states[:, :2]])
  expected = prior.rows(rows)
  for field, value in batch._asdict().items():
    np.testing.assert_array_equal(value, getattr(expected, field), err_msg=field)


def test_device_mixing_counts(datasets):
  vocab, prior, target = datasets
  mixed = jax.jit(device_data.sample_mixed_batch, static_argnums=(3, 4, 5))
  batch = mixed(device_data.to_device(prior), device_data.to_device(target), jax.random.key(1),
                20, 18, vocab.size)
  task_ids = np.asarray(batch.tasks).argmax(axis=1)
  np.testing.assert_array_equal(task_ids, [0] * 18 + [1] * 2)
  with pytest.raises(ValueError, match="prior_count"):
    device_data.sample_mixed_batch(None, None, jax.random.key(0), 4, 5, vocab.size)
