"""The loss functions against independent numpy references on random inputs."""

import jax.numpy as jnp
import numpy as np
import pytest

from ptr_jax.agents import losses


def _np_logsumexp(x, axis):
  top = x.max(axis=axis, keepdims=True)
  return (top + np.log(np.exp(x - top).sum(axis=axis, keepdims=True))).squeeze(axis)


@pytest.mark.parametrize("importance_sampling", [True, False])
@pytest.mark.parametrize("temperature", [1.0, 0.5])
def test_cql_gap_matches_numpy(importance_sampling, temperature):
  rng = np.random.default_rng(1)
  num_qs, samples, batch, action_dim = 2, 4, 6, 7
  q_data = rng.normal(size=(num_qs, batch))
  q_uniform = rng.normal(size=(num_qs, samples, batch))
  q_policy = rng.normal(size=(num_qs, samples, batch))
  log_probs = rng.normal(size=(samples, batch))

  # Reference written out per critic and per state, as CQL(H) defines it.
  expected = np.zeros(num_qs)
  for i in range(num_qs):
    for b in range(batch):
      values = []
      for j in range(samples):
        values.append(q_uniform[i, j, b] - (np.log(0.5**action_dim) if importance_sampling else 0))
      for j in range(samples):
        values.append(q_policy[i, j, b] - (log_probs[j, b] if importance_sampling else 0))
      values = np.array(values) / temperature
      expected[i] += (temperature * _np_logsumexp(values, 0) - q_data[i, b]) / batch
  gap, _ = losses.cql_gap(jnp.asarray(q_data), jnp.asarray(q_uniform), jnp.asarray(q_policy),
                          jnp.asarray(log_probs), action_dim,
                          importance_sampling=importance_sampling, temperature=temperature)
  np.testing.assert_allclose(np.asarray(gap), expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("backup", ["max", "mean", "entropy"])
def test_td_target_matches_numpy(backup):
  rng = np.random.default_rng(2)
  rewards, masks = rng.normal(size=5), np.array([1.0, 0.0, 1.0, 1.0, 0.0])
  next_q, log_probs = rng.normal(size=(2, 3, 5)), rng.normal(size=(3, 5))
  temperature, discount = 0.3, 0.9
  q_min = np.minimum(next_q[0], next_q[1])
  value = {"max": q_min.max(0), "mean": q_min.mean(0),
           "entropy": (q_min - temperature * log_probs).mean(0)}[backup]
  expected = rewards + discount * masks * value
  got = losses.td_target(jnp.asarray(rewards), jnp.asarray(masks), jnp.asarray(next_q),
                         jnp.asarray(log_probs), temperature, discount=discount, backup=backup)
  np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-5, atol=1e-6)


def test_td_target_clips_to_the_value_range():
  rewards, masks = np.array([-1.0, 10.0, -1.0, -1.0]), np.array([1.0, 0.0, 1.0, 1.0])
  next_q = np.array([[[-80.0, 3.0, 20.0, -40.0]], [[-70.0, 2.0, 30.0, -45.0]]])  # (2, 1, 4)
  args = (jnp.asarray(rewards), jnp.asarray(masks), jnp.asarray(next_q), jnp.zeros((1, 4)), 1.0)
  unclipped = rewards + 0.98 * masks * np.minimum(next_q[0, 0], next_q[1, 0])
  got = losses.td_target(*args, discount=0.98, backup="max", value_range=(-50.0, 10.0))
  np.testing.assert_allclose(np.asarray(got), np.clip(unclipped, -50.0, 10.0), rtol=1e-6)
  assert unclipped.min() < -50.0 and unclipped.max() > 10.0  # both ends are exercised
  np.testing.assert_allclose(np.asarray(losses.td_target(*args, discount=0.98, backup="max")),
                             unclipped, rtol=1e-6)
  with pytest.raises(ValueError, match="target_q_range"):
    losses.td_target(*args, discount=0.98, backup="max", value_range=(10.0, -50.0))


def test_critic_loss_sums_bellman_and_weighted_gap():
  rng = np.random.default_rng(3)
  q_data, target, gap = rng.normal(size=(2, 8)), rng.normal(size=8), rng.normal(size=2)
  loss, info = losses.critic_loss(jnp.asarray(q_data), jnp.asarray(target), jnp.asarray(gap), 10.0)
  expected = ((q_data - target) ** 2).mean(1).sum() + 10.0 * gap.sum()
  np.testing.assert_allclose(float(loss), expected, rtol=1e-5)
  np.testing.assert_allclose(float(info["bellman"]), ((q_data - target) ** 2).mean(), rtol=1e-5)


def test_actor_and_temperature_losses():
  q = np.array([[1.0, 2.0], [0.5, 3.0]])
  log_probs = np.array([-1.0, -2.0])
  got = losses.actor_loss(jnp.asarray(q), jnp.asarray(log_probs), 0.1)
  np.testing.assert_allclose(float(got), np.mean(0.1 * log_probs - np.array([0.5, 2.0])), rtol=1e-6)
  got = losses.temperature_loss(jnp.log(0.1), jnp.asarray(log_probs), -7.0)
  np.testing.assert_allclose(float(got), -np.mean(0.1 * (log_probs - 7.0)), rtol=1e-5)


def test_advantage_weights_are_one_for_the_best_action_and_clipped():
  q_data = jnp.array([1.0, 0.0, 5.0])
  q_samples = jnp.array([[0.0, 1.0, 2.0], [0.5, 2.0, 1.0]])
  weights = losses.advantage_weights(q_data, q_samples, beta=1.0, max_weight=1.0)
  np.testing.assert_allclose(np.asarray(weights), [1.0, np.exp(-2.0), 1.0], rtol=1e-6)


def test_weighted_cross_entropy_matches_numpy():
  rng = np.random.default_rng(4)
  logits, targets = rng.normal(size=(3, 2, 5)), rng.integers(0, 5, (3, 2))
  weights = np.array([1.0, 0.5, 0.0])
  log_p = logits - _np_logsumexp(logits, -1)[..., None]
  picked = np.take_along_axis(log_p, targets[..., None], -1)[..., 0].sum(-1)
  got = losses.weighted_cross_entropy(jnp.asarray(logits), jnp.asarray(targets),
                                      jnp.asarray(weights))
  np.testing.assert_allclose(float(got), -(weights * picked).mean(), rtol=1e-5)
