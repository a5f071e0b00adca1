"""The CQL (PTR) and BC agents: structure, determinism, compilation, learning."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ptr_jax.agents import bc, common, cql, losses
from ptr_jax.data.labels import TransitionConfig, label_episode
from ptr_jax.types import Batch
from tests.conftest import jitted_update, random_batch, tiny_bc_config, tiny_cql_config


def _tree_equal(a, b):
  return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def _max_abs(tree):
  return max(float(jnp.abs(x).max()) for x in jax.tree.leaves(tree))


@pytest.fixture(scope="module")
def cql_setup(batch):
  config = tiny_cql_config()
  state = cql.create(config, jax.random.key(0), batch)
  return config, state


def test_create_shapes_and_targets(cql_setup):
  config, state = cql_setup
  assert set(state.params) == {"critic", "policy", "temperature"}
  assert set(state.opt_states) == set(state.params)
  assert _tree_equal(state.target_params["critic"], state.params["critic"])
  np.testing.assert_allclose(float(jnp.exp(state.params["temperature"])), config.init_temperature)


def test_each_loss_reaches_only_its_subtree(cql_setup, batch):
  config, state = cql_setup
  _, prepared = cql._prepare(state, batch, config)
  reach = {"critic": {"critic"}, "actor": {"policy"}, "temperature": {"temperature"}}
  grads_of = jax.jit(lambda params: {
      term: jax.grad(lambda p: cql.loss_terms(p, state, batch, prepared, config=config)[0][term])(
          params) for term in reach})
  all_grads = grads_of(state.params)
  for term, subtrees in reach.items():
    for name, grad in all_grads[term].items():
      assert (_max_abs(grad) > 0) == (name in subtrees), (term, name)


def test_actor_bc_weight_adds_the_actors_squared_error_to_the_actor_loss_alone(cql_setup, batch):
  """cql.actor_bc_weight w adds w * mean_b ||tanh(mean(s_b)) - a_b||^2 to the actor's loss."""
  config, state = cql_setup
  _, prepared = cql._prepare(state, batch, config)
  terms_of = lambda c: cql.loss_terms(state.params, state, batch, prepared, config=c)[0]
  plain, weighted = terms_of(config), terms_of(tiny_cql_config(**{"cql.actor_bc_weight": 2.5}))
  policy = common.make_policy(config, 7, train=True)
  mean, _ = policy.apply({"params": state.params["policy"]}, prepared.images, batch.states,
                         batch.tasks)
  squared_error = ((np.tanh(np.asarray(mean, np.float64)) - batch.actions) ** 2).sum(-1).mean()
  assert squared_error > 0.1
  np.testing.assert_allclose(float(weighted["actor"] - plain["actor"]), 2.5 * squared_error,
                             rtol=1e-4)
  for term in ("critic", "temperature"):
    np.testing.assert_allclose(float(weighted[term]), float(plain[term]), rtol=1e-6)


def test_lagrange_loss_reaches_only_alpha(batch):
  config = tiny_cql_config(**{"cql.lagrange": True})
  state = cql.create(config, jax.random.key(0), batch)
  _, prepared = cql._prepare(state, batch, config)
  grads = jax.grad(lambda p: cql.loss_terms(p, state, batch, prepared, config=config)[0]
                   ["lagrange"])(state.params)
  assert {name for name, g in grads.items() if _max_abs(g) > 0} == {"lagrange"}


def test_critic_loss_matches_numpy_reference(batch):
  """Recompute the critic loss of one step from the network outputs and numpy formulas."""
  config = tiny_cql_config(**{"augment.enabled": False})
  state = cql.create(config, jax.random.key(1), batch)
  _, prepared = cql._prepare(state, batch, config)
  terms, (metrics, _) = cql.loss_terms(state.params, state, batch, prepared, config=config)
  images = jnp.asarray(batch.images, jnp.float32) / 255.0
  np.testing.assert_allclose(np.asarray(prepared.images), np.asarray(images))
  critic = common.make_critic(config, train=True)
  variables = {"params": state.params["critic"]}
  q = lambda acts: np.asarray(critic.apply(variables, images, batch.tasks, acts), np.float64)
  n, (size, dims) = config.cql.num_sampled_actions, batch.actions.shape
  # Re-draw the same samples from the same keys.
  uniform = np.asarray(jax.random.uniform(prepared.uniform_key, (n, size, dims), minval=-1.0,
                                          maxval=1.0))
  policy = common.make_policy(config, 7, train=True)
  mean, log_std = policy.apply({"params": state.params["policy"]}, images, batch.states,
                               batch.tasks)
  pi_actions, pi_log_probs = jax.tree.map(np.asarray, cql.TanhGaussian.sample(
      mean, log_std, prepared.policy_sample_key, n))
  q_data = q(batch.actions)
  ood = np.stack([q(a) for a in uniform] + [q(a) for a in pi_actions], axis=1)  # (Q, 2n, B)
  ood[:, :n] -= dims * np.log(0.5)
  ood[:, n:] -= pi_log_probs[None]
  top = ood.max(axis=1)
  lse = top + np.log(np.exp(ood - top[:, None]).sum(axis=1))
  gap = (lse - q_data).mean(axis=1)
  target = np.asarray(prepared.target_q, np.float64)
  expected = (((q_data - target) ** 2).mean(axis=1) + config.cql.alpha * gap).sum()
  np.testing.assert_allclose(float(terms["critic"]), expected, rtol=2e-4)
  np.testing.assert_allclose(float(metrics["cql_gap"]), gap.mean(), rtol=2e-4, atol=1e-5)


def test_bellman_target_uses_max_over_sampled_next_actions(batch):
  config = tiny_cql_config(**{"augment.enabled": False})
  state = cql.create(config, jax.random.key(2), batch)
  _, prepared = cql._prepare(state, batch, config)
  next_images = jnp.asarray(batch.next_images, jnp.float32) / 255.0
  critic = common.make_critic(config, train=False)
  # Recompute with the key that _prepare used: the 4th split of the state's rng.
  backup_key = jax.random.split(state.rng, 6)[3]
  policy = common.make_policy(config, 7, train=False)
  mean, log_std = policy.apply({"params": state.params["policy"]}, next_images, batch.next_states,
                               batch.tasks)
  actions, _ = cql.TanhGaussian.sample(mean, log_std, backup_key, config.cql.num_backup_actions)
  q = np.stack([np.asarray(critic.apply({"params": state.target_params["critic"]}, next_images,
                                        batch.tasks, a)) for a in actions], axis=1)  # (Q, S, B)
  value = q.min(axis=0).max(axis=0)
  expected = batch.rewards + config.discount * batch.masks * value
  np.testing.assert_allclose(np.asarray(prepared.target_q), expected, rtol=1e-4, atol=1e-5)
  # cql.target_q_range clips that target; bounds inside its spread clip some rows at each end.
  low, high = (float(v) for v in np.quantile(expected, [0.25, 0.75]))
  config.cql.target_q_range = (low, high)
  _, clipped = cql._prepare(state, batch, config)
  np.testing.assert_allclose(np.asarray(clipped.target_q), np.clip(expected, low, high),
                             rtol=1e-4, atol=1e-5)


def test_polyak_update():
  target = {"w": jnp.array([0.0, 1.0])}
  online = {"w": jnp.array([1.0, 3.0])}
  np.testing.assert_allclose(np.asarray(common.polyak(target, online, 0.25)["w"]), [0.25, 1.5])


def test_update_moves_targets_by_polyak_rate(cql_setup, batch):
  config, state = cql_setup
  update = jitted_update(cql, config, donate=True)
  new_state, _ = update(jax.tree.map(lambda x: x.copy(), state), batch)  # the fixture's stays
  rate = config.target_update_rate
  expected = common.polyak(state.target_params["critic"], new_state.params["critic"], rate)
  for got, want in zip(jax.tree.leaves(new_state.target_params["critic"]), jax.tree.leaves(expected)):
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-7)
  assert not _tree_equal(new_state.params["critic"], state.params["critic"])
  assert int(new_state.step) == 1


def test_saturation_metrics_count_actions_at_the_bounds(cql_setup, batch):
  """actor_at_bound: the share of tanh(mean) within 0.01 of +-1; data_at_bound: the batch's."""
  config, state = cql_setup
  update = jitted_update(cql, config, donate=True)
  # The data's gripper at its bounds (1 of 7 dimensions), the other dimensions inside.
  actions = np.full_like(batch.actions, 0.5)
  actions[:, -1] = np.where(np.arange(actions.shape[0]) % 2, 1.0, -1.0)
  batch = batch._replace(actions=actions)
  for bias, expected in ((10.0, 1.0), (0.0, 0.0)):  # tanh(10) = 1 - 4e-9; tanh(0) = 0
    params = dict(state.params)
    mean_layer = params["policy"]["mean_layer"]
    params["policy"] = {**params["policy"], "mean_layer": {
        "kernel": jnp.zeros_like(mean_layer["kernel"]),
        "bias": jnp.full_like(mean_layer["bias"], bias)}}
    test_state = jax.tree.map(lambda x: x.copy(), state.replace(params=params))
    _, metrics = update(test_state, batch)
    assert float(metrics["actor_at_bound"]) == expected
    np.testing.assert_allclose(float(metrics["data_at_bound"]), 1 / 7, rtol=1e-6)


def test_step_compiles_once_and_donates(batch):
  config = tiny_cql_config()
  update = jitted_update(cql, config, donate=True)
  state = cql.create(config, jax.random.key(0), batch)
  for seed in range(3):
    old_state = state
    state, metrics = update(state, random_batch(seed))
    assert all(leaf.is_deleted() for leaf in jax.tree.leaves(old_state.params))  # donated
  jax.block_until_ready(metrics)
  assert update._cache_size() == 1  # new batches (same shapes) did not compile it again


def test_same_seed_same_result_and_no_nans(batch):
  config = tiny_cql_config()
  update = jitted_update(cql, config, donate=True)

  def run(seed):
    state = cql.create(config, jax.random.key(seed), batch)
    history = []
    for step in range(12):
      state, metrics = update(state, random_batch(step))
      history.append({k: float(v) for k, v in metrics.items()})
    return state, history

  state_a, history_a = run(0)
  state_b, history_b = run(0)
  assert history_a == history_b and _tree_equal(state_a.params, state_b.params)
  assert all(np.isfinite(v) for h in history_a for v in h.values())
  assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(state_a.params))
  state_c, _ = run(1)
  assert not _tree_equal(state_a.params, state_c.params)


def test_config_variants_train_together(batch):
  """bf16 compute, the shared critic encoder, BatchNorm, policy samples at s', the entropy
  backup and the Lagrange-tuned alpha in one update (one compile for all of them)."""
  config = tiny_cql_config(**{"compute_dtype": "bfloat16", "critic.share_encoder": True,
                              "encoder.norm": "batch", "cql.sample_next_actions": True,
                              "cql.backup": "entropy", "cql.lagrange": True})
  state = cql.create(config, jax.random.key(0), batch)
  new_state, metrics = jitted_update(cql, config)(state, batch)
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(new_state.params))  # bf16 compute
  assert np.isfinite(float(metrics["critic_loss"])) and np.isfinite(float(metrics["alpha"]))
  np.testing.assert_allclose(float(metrics["alpha"]), np.exp(float(state.params["lagrange"])))
  assert float(new_state.params["lagrange"]) != float(state.params["lagrange"])  # alpha is tuned
  assert not _tree_equal(new_state.batch_stats["critic"], state.batch_stats["critic"])
  assert not _tree_equal(new_state.batch_stats["policy"], state.batch_stats["policy"])


def _toy_bandit(image_size=8, copies=8):
  """Two states (two textured images), one-step episodes: the data holds the actions u and v
  in both, u rewarded (1) in state 0 and v in state 1, the other one not (0). The gripper
  dimension is +-1, saturated as in the demonstrations. (Textured images: on a constant image
  GroupNorm divides rounding noise by ~0.)"""
  u = np.array([0.5] * 6 + [1.0], np.float32)
  v = np.array([-0.5] * 6 + [-1.0], np.float32)
  frames = np.random.default_rng(0).integers(0, 256, (2, image_size, image_size, 3),
                                             dtype=np.uint8)
  state = np.tile([0, 0, 1, 1], copies)
  actions = np.tile(np.stack([u, v, v, u]), (copies, 1))
  rewards = np.tile(np.array([1, 0, 1, 0], np.float32), copies)
  n = state.size
  return Batch(images=frames[state], states=np.zeros((n, 7), np.float32), actions=actions,
               rewards=rewards, masks=np.zeros(n, np.float32), next_images=frames[state],
               next_states=np.zeros((n, 7), np.float32),
               tasks=np.eye(3, dtype=np.float32)[np.zeros(n, int)]), frames, (u, v)


def test_cql_learns_toy_bandit():
  """In each state CQL must rank both data actions far above out-of-distribution ones, and its
  greedy policy must pick that state's rewarded action, gripper sign included. (Between the two
  data actions the Q ranking is not asserted: the policy's samples sit on the rewarded action,
  so the CQL term pushes its Q down too, and the order flips with the seed.)"""
  batch, frames, (u, v) = _toy_bandit()
  config = tiny_cql_config(**{"cql.alpha": 1.0, "augment.enabled": False, "init_temperature": 0.1,
                              "optim.policy_lr": 1e-3, "optim.critic_lr": 1e-3,
                              "optim.temperature_lr": 3e-3})
  state = cql.create(config, jax.random.key(0), batch)
  update = jitted_update(cql, config, donate=True, long_run=True)
  for _ in range(300):  # the OOD margin below is ~9 at 300 steps and ~20 at 500 (2026-12-19)
    state, metrics = update(state, batch)
  assert np.isfinite(float(metrics["critic_loss"]))
  zeros, task = np.zeros((1, 7), np.float32), batch.tasks[:1]
  ood = np.random.default_rng(0).uniform(-1, 1, (64, 7)).astype(np.float32)
  for frame, (rewarded, other) in zip(frames, [(u, v), (v, u)]):
    n = len(ood) + 2
    q = np.asarray(cql.q_values(
        state, np.repeat(frame[None], n, axis=0), np.repeat(zeros, n, axis=0),
        np.repeat(task, n, axis=0), jnp.asarray(np.concatenate([[rewarded, other], ood])),
        config=config)).min(axis=0)
    assert min(q[:2]) > np.percentile(q[2:], 90) + 5.0
    greedy = np.asarray(cql.sample_actions(state, frame[None], zeros, task, config=config))[0]
    assert np.linalg.norm(greedy - rewarded) < 0.5 * np.linalg.norm(greedy - other)
    assert np.sign(greedy[-1]) == rewarded[-1]


def test_cql_bootstraps_to_the_chain_values():
  """End to end through `update` (rewards, masks, s', discount, target critics, Polyak): on a
  deterministic chain labelled by `label_episode` as demonstrations are (reward 10 and terminal
  on the last 3 steps, -1 before), with actions uniform over [-1, 1] that do not change the next
  state, Q(s_t, a) must converge to the chain's values V_t = -1 + gamma V_{t+1} for any action.
  With alpha 0 the update draws no CQL action samples."""
  length, copies, gamma = 6, 8, 0.8
  frames = np.random.default_rng(0).integers(0, 256, (length, 8, 8, 3), dtype=np.uint8)
  steps = np.tile(np.arange(length), copies)
  labels = label_episode(np.zeros((length, 7), np.float32), TransitionConfig())
  values = np.zeros(length)
  for t in reversed(range(length)):
    values[t] = 10.0 if t >= length - 3 else -1.0 + gamma * values[t + 1]

  def chain_batch(seed):
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps.size, 7)).astype(np.float32)
    return Batch(images=frames[steps], states=np.zeros((steps.size, 7), np.float32),
                 actions=actions, rewards=labels.rewards[steps], masks=labels.masks[steps],
                 next_images=frames[labels.next_steps[steps]],
                 next_states=np.zeros((steps.size, 7), np.float32),
                 tasks=np.eye(3, dtype=np.float32)[np.zeros(steps.size, int)])

  config = tiny_cql_config(**{"cql.alpha": 0.0, "augment.enabled": False, "discount": gamma,
                              "target_update_rate": 0.05, "optim.critic_lr": 3e-3})
  state = cql.create(config, jax.random.key(0), chain_batch(0))
  update = jitted_update(cql, config, donate=True, long_run=True)
  for seed in range(300):
    state, metrics = update(state, chain_batch(seed))
  assert "q_uniform" not in metrics and float(metrics["cql_gap"]) == 0.0  # alpha 0: no samples
  probe = chain_batch(10_000)  # actions never trained on
  q = np.asarray(cql.q_values(state, probe.images, probe.states, probe.tasks,
                              jnp.asarray(probe.actions), config=config)).min(axis=0)
  per_step = np.array([q[steps == t].mean() for t in range(length)])
  np.testing.assert_allclose(per_step, values, atol=0.3)
  assert np.abs(q - values[steps]).max() < 1.0


@pytest.mark.parametrize("kind", ["deterministic", "autoregressive"])
def test_bc_overfits_a_tiny_dataset(kind):
  rng = np.random.default_rng(0)
  batch = random_batch(0, batch_size=4)
  batch = batch._replace(actions=rng.uniform(-0.8, 0.8, (4, 7)).astype(np.float32))
  config = tiny_bc_config(kind)
  config.policy.dropout_rate = 0.0
  config.augment.enabled = False
  config.optim.policy_lr = 3e-3
  state = bc.create(config, jax.random.key(0), batch)
  update = jitted_update(bc, config, donate=True)
  for _ in range(250):
    state, metrics = update(state, batch)
  predicted = np.asarray(bc.sample_actions(state, batch.images, batch.states, batch.tasks,
                                           config=config))
  tolerance = 0.05 if kind == "deterministic" else 2.0 / config.policy.num_bins + 1e-3
  assert np.abs(predicted - batch.actions).max() < tolerance


def test_awbc_weights_come_from_the_frozen_critic_and_it_stays_frozen(batch):
  cql_config = tiny_cql_config()
  frozen = cql.create(cql_config, jax.random.key(5), batch)
  config = tiny_bc_config("deterministic")
  config.awbc.enabled = True
  config.awbc.agent = cql_config
  with pytest.raises(ValueError, match="frozen_agent"):
    bc.create(config, jax.random.key(0), batch)
  state = bc.create(config, jax.random.key(0), batch, frozen_agent=frozen)
  new_state, metrics = jitted_update(bc, config)(state, batch)
  assert 0.0 < float(metrics["weight_mean"]) <= 1.0
  assert float(metrics["weight_mean"]) < 1.0  # a random critic prefers some sampled actions
  assert _tree_equal(new_state.frozen, state.frozen)
  assert not _tree_equal(new_state.params, state.params)


def test_sample_actions_are_bounded_and_need_a_key_to_be_stochastic(cql_setup, batch):
  config, state = cql_setup
  actions = cql.sample_actions(state, batch.images, batch.states, batch.tasks, config=config)
  assert actions.shape == (8, 7) and float(jnp.abs(actions).max()) <= 1.0
  with pytest.raises(ValueError, match="rng"):
    cql.sample_actions(state, batch.images, batch.states, batch.tasks, config=config,
                       deterministic=False)
  noisy = cql.sample_actions(state, batch.images, batch.states, batch.tasks, jax.random.key(0),
                             config=config, deterministic=False)
  assert not np.allclose(noisy, actions)


def test_create_rejects_mismatched_config(batch):
  with pytest.raises(ValueError, match="action_dim"):
    cql.create(tiny_cql_config(action_dim=6), jax.random.key(0), batch)
  with pytest.raises(ValueError, match="gaussian"):
    cql.create(tiny_cql_config(**{"policy.kind": "deterministic"}), jax.random.key(0), batch)
  with pytest.raises(ValueError, match="kind"):
    bc.create(tiny_cql_config(), jax.random.key(0), batch)
