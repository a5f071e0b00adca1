"""Multi-task CQL(H), the PTR learner (paper Sec. 4.1), as pure functions over `AgentState`.

    state = cql.create(config, jax.random.key(0), example_batch)
    update = jax.jit(functools.partial(cql.update, config=config), donate_argnums=0)
    state, metrics = update(state, batch)

Per step each network encodes each image once: the policy encodes s and s', the critic ensemble
encodes s, the target ensemble encodes s'. All critic evaluations (data action, uniform and policy
samples) share the embedding of s and run as one decoder batch; the actor reuses that embedding
with the critic held fixed. One `value_and_grad` over all subtrees is exact because every loss only
reaches its own subtree (the others enter through stop_gradient); each subtree then takes a step of
its own optimiser.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ptr_jax.agents import common, losses
from ptr_jax.agents.augment import augment
from ptr_jax.agents.common import AgentState
from ptr_jax.networks import TanhGaussian
from ptr_jax.types import Batch


def _at_bound(actions, margin: float = 0.01):
  """The share of action dimensions within `margin` of the [-1, 1] bounds: for the actor's
  deterministic tanh(mean) a saturated policy, whose gradient through tanh vanishes, next to the
  data's share (a binary gripper sits at the bounds by design)."""
  return (jnp.abs(actions) > 1.0 - margin).mean()


def _target_entropy(config, action_dim: int) -> float:
  return config.target_entropy or -float(action_dim)


def _cql_active(config) -> bool:
  # No dead losses: with alpha = 0 and no Lagrange tuning the CQL samples are never drawn.
  return config.cql.lagrange or config.cql.alpha > 0


def _optimizers(config):
  o = config.optim
  txs = dict(critic=common.adam(o.critic_lr, o.grad_clip),
             policy=common.adam(o.policy_lr, o.grad_clip),
             temperature=common.adam(o.temperature_lr, 0.0))
  if config.cql.lagrange:
    txs["lagrange"] = common.adam(o.lagrange_lr, 0.0)
  return txs


def create(config, rng, batch: Batch) -> AgentState:
  """Initialises critic ensemble, policy, temperature and targets from a batch's shapes."""
  if config.kind != "cql":
    raise ValueError(f"cql.create got an agent config of kind {config.kind!r}")
  if config.policy.kind != "gaussian":
    raise ValueError("CQL needs policy.kind='gaussian' (it samples actions and their log-densities)")
  example = common.example_rows(batch)
  action_dim = common.check_action_dim(config, example.actions)
  rng, critic_key, policy_key = jax.random.split(rng, 3)
  critic = common.make_critic(config, train=False)
  policy = common.make_policy(config, action_dim, train=False)
  critic_params, critic_stats = common.split_variables(common.init_variables(critic, 
      critic_key, example.images, example.tasks, example.actions,
      common.critic_states(config, example.states)))
  policy_params, policy_stats = common.split_variables(common.init_variables(
      policy, policy_key, example.images, example.states, example.tasks))
  params = dict(critic=critic_params, policy=policy_params,
                temperature=jnp.log(jnp.asarray(config.init_temperature, jnp.float32)))
  if config.cql.lagrange:
    params["lagrange"] = jnp.log(jnp.asarray(config.cql.alpha or 1.0, jnp.float32))
  txs = _optimizers(config)
  return AgentState(
      step=jnp.zeros((), jnp.int32), rng=rng, params=params,
      batch_stats=dict(critic=critic_stats, policy=policy_stats),
      opt_states={name: tx.init(params[name]) for name, tx in txs.items()},
      target_params=dict(critic=jax.tree.map(jnp.array, critic_params)),
      target_batch_stats=dict(critic=jax.tree.map(jnp.array, critic_stats)),
      frozen={})


def _decode(critic, params, stats, embeddings, tasks, actions, states, config):
  """Q of (S, B, A) actions on one embedding per state -> (num_qs, S, B)."""
  num_samples, batch_size, action_dim = actions.shape
  ensemble_axis = not config.critic.share_encoder
  q, _ = common.apply(
      critic, params, stats, common.tile_rows(embeddings, num_samples, ensemble_axis=ensemble_axis),
      common.tile_rows(tasks, num_samples), actions.reshape(num_samples * batch_size, action_dim),
      None if states is None else common.tile_rows(states, num_samples),
      method=type(critic).decode)
  return q.reshape(q.shape[0], num_samples, batch_size)


class _Prepared(NamedTuple):
  """What the losses need that carries no gradient: augmented images, the Bellman target, the
  policy at s' and the keys of the samples drawn inside the loss."""

  images: jax.Array
  next_images: jax.Array
  target_q: jax.Array
  next_mean: jax.Array
  next_log_std: jax.Array
  alpha: jax.Array
  uniform_key: jax.Array
  policy_sample_key: jax.Array
  next_sample_key: jax.Array
  actor_key: jax.Array


def _prepare(state: AgentState, batch: Batch, config) -> tuple[jax.Array, _Prepared]:
  """Splits the step's keys, augments s and s' independently and computes the Bellman target
  (policy and target critics at s', outside the gradient). Returns (next rng, prepared)."""
  rng, augment_key, next_augment_key, backup_key, cql_key, actor_key = jax.random.split(
      state.rng, 6)
  critic = common.make_critic(config, train=True)
  policy = common.make_policy(config, config.action_dim, train=True)
  params, stats, cql = state.params, state.batch_stats, config.cql
  images = augment(augment_key, batch.images, config.augment)
  next_images = augment(next_augment_key, batch.next_images, config.augment)
  (next_mean, next_log_std), _ = common.apply(policy, params["policy"], stats["policy"],
                                               next_images, batch.next_states, batch.tasks)
  num_backup = cql.num_backup_actions if cql.backup == "max" else 1
  next_actions, next_log_probs = TanhGaussian.sample(next_mean, next_log_std, backup_key,
                                                     num_backup)
  target_embeddings, _ = common.apply(critic, state.target_params["critic"],
                                      state.target_batch_stats["critic"], next_images,
                                      method=type(critic).encode)
  next_q = _decode(critic, state.target_params["critic"], state.target_batch_stats["critic"],
                   target_embeddings, batch.tasks, next_actions,
                   common.critic_states(config, batch.next_states), config)
  target_q = losses.td_target(batch.rewards, batch.masks, next_q, next_log_probs,
                              jnp.exp(params["temperature"]), discount=config.discount,
                              backup=cql.backup, value_range=cql.target_q_range)
  alpha = jnp.exp(params["lagrange"]) if cql.lagrange else jnp.asarray(cql.alpha, jnp.float32)
  uniform_key, policy_sample_key, next_sample_key = jax.random.split(cql_key, 3)
  return rng, _Prepared(images, next_images, target_q, next_mean, next_log_std,
                        jax.lax.stop_gradient(jnp.clip(alpha, 0.0, 1e6)), uniform_key,
                        policy_sample_key, next_sample_key, actor_key)


def loss_terms(params, state: AgentState, batch: Batch, prepared: _Prepared, *, config):
  """The separate losses of one step: {"critic", "actor", "temperature"[, "lagrange"]}.

  Each reaches only its own params subtree (the others enter through stop_gradient), so the
  gradient of their sum is every loss's gradient on its own subtree. Returns
  (losses, (metrics, new batch_stats)).
  """
  batch_size, action_dim = batch.actions.shape
  critic = common.make_critic(config, train=True)
  policy = common.make_policy(config, action_dim, train=True)
  stats, cql, p = state.batch_stats, config.cql, prepared
  critic_states = common.critic_states(config, batch.states)
  num_samples = cql.num_sampled_actions

  embeddings, critic_stats = common.apply(critic, params["critic"], stats["critic"], p.images,
                                          method=type(critic).encode, update_stats=True)
  (mean, log_std), policy_stats = common.apply(policy, params["policy"], stats["policy"],
                                               p.images, batch.states, batch.tasks,
                                               update_stats=True)
  # Every action the critic scores at s, as one (S, B, A) decoder batch on one embedding.
  groups = [batch.actions[None]]
  if _cql_active(config):
    uniform = jax.random.uniform(p.uniform_key, (num_samples, batch_size, action_dim),
                                 minval=-1.0, maxval=1.0)
    policy_actions, policy_log_probs = TanhGaussian.sample(
        *jax.lax.stop_gradient((mean, log_std)), p.policy_sample_key, num_samples)
    groups += [uniform, policy_actions]
    if cql.sample_next_actions:  # pi(.|s') samples scored at s [reference CQL]
      extra, extra_log_probs = TanhGaussian.sample(p.next_mean, p.next_log_std,
                                                   p.next_sample_key, num_samples)
      groups.append(extra)
      policy_log_probs = jnp.concatenate([policy_log_probs, extra_log_probs], axis=0)
  q_all = _decode(critic, params["critic"], stats["critic"], embeddings, batch.tasks,
                  jnp.concatenate(groups, axis=0), critic_states, config)
  q_data = q_all[:, 0]
  if _cql_active(config):
    gap, _ = losses.cql_gap(q_data, q_all[:, 1:1 + num_samples], q_all[:, 1 + num_samples:],
                            policy_log_probs, action_dim,
                            importance_sampling=cql.importance_sampling,
                            temperature=cql.temperature)
  else:
    gap = jnp.zeros((q_data.shape[0],))
  critic_loss, critic_info = losses.critic_loss(q_data, p.target_q, gap, p.alpha)

  # Actor: the critic is fixed (stop_gradient on its params and on the embedding of s).
  actions, log_probs = TanhGaussian.sample(mean, log_std, p.actor_key, 1)
  deterministic = TanhGaussian.mode(mean)  # the action PTR evaluates
  actor_bc = losses.weighted_mse(deterministic, batch.actions, jnp.ones((batch_size,)))
  q_actor = _decode(critic, jax.lax.stop_gradient(params["critic"]), stats["critic"],
                    jax.lax.stop_gradient(embeddings), batch.tasks, actions, critic_states,
                    config)[:, 0]
  temperature = jnp.exp(params["temperature"])
  terms = dict(
      critic=critic_loss,
      actor=(losses.actor_loss(q_actor, log_probs[0], jax.lax.stop_gradient(temperature))
             + cql.actor_bc_weight * actor_bc),  # beside SAC's loss: the BC anchor (0 = off)
      temperature=losses.temperature_loss(params["temperature"], log_probs[0],
                                          _target_entropy(config, action_dim)))
  if cql.lagrange:
    terms["lagrange"] = losses.lagrange_loss(params["lagrange"], gap, cql.target_action_gap)
  metrics = dict(critic_loss=critic_loss, bellman_loss=critic_info["bellman"], cql_gap=gap.mean(),
                 actor_loss=terms["actor"], actor_bc=actor_bc, temperature_loss=terms["temperature"],
                 q_data=q_data.mean(), q_actor=q_actor.mean(), entropy=-log_probs.mean(),
                 policy_std=jnp.exp(log_std).mean(),
                 actor_at_bound=_at_bound(deterministic), data_at_bound=_at_bound(batch.actions),
                 temperature=temperature, alpha=p.alpha,
                 target_q=p.target_q.mean(), reward=batch.rewards.mean())
  if _cql_active(config):
    metrics.update(q_uniform=q_all[:, 1:1 + num_samples].mean(),
                   q_policy=q_all[:, 1 + num_samples:1 + 2 * num_samples].mean())
  return terms, (metrics, dict(critic=critic_stats, policy=policy_stats))


def update(state: AgentState, batch: Batch, *, config) -> tuple[AgentState, dict]:
  """One PTR/CQL step on `batch`; returns the new state and scalar metrics."""
  rng, prepared = _prepare(state, batch, config)

  def total_loss(params):
    terms, aux = loss_terms(params, state, batch, prepared, config=config)
    return sum(terms.values()), aux

  (_, (metrics, new_stats)), grads = jax.value_and_grad(total_loss, has_aux=True)(state.params)
  params, opt_states, grad_norms = common.apply_gradients(_optimizers(config), state.params,
                                                          state.opt_states, grads)
  rate = config.target_update_rate
  target_params = dict(critic=common.polyak(state.target_params["critic"], params["critic"], rate))
  target_stats = dict(critic=common.polyak(state.target_batch_stats["critic"], new_stats["critic"],
                                           rate))
  metrics.update({f"grad_norm/{name}": norm for name, norm in grad_norms.items()})
  new_state = state.replace(step=state.step + 1, rng=rng, params=params, batch_stats=new_stats,
                            opt_states=opt_states, target_params=target_params,
                            target_batch_stats=target_stats)
  return new_state, metrics


def sample_actions(state: AgentState, images, states, tasks, rng=None, *, config,
                   deterministic: bool = True):
  """Actions in [-1, 1]^A for uint8 images (B,H,W,3), states (B,7), one-hot tasks (B,N).

  deterministic: tanh(mean), as PTR evaluates; else one sample (rng required).
  """
  policy = common.make_policy(config, config.action_dim, train=False)
  (mean, log_std), _ = common.apply(policy, state.params["policy"], state.batch_stats["policy"],
                                    jnp.asarray(images, jnp.float32) / 255.0, states, tasks)
  if deterministic:
    return TanhGaussian.mode(mean)
  if rng is None:
    raise ValueError("sample_actions(deterministic=False) needs an rng key")
  return TanhGaussian.sample(mean, log_std, rng, 1)[0][0]


def q_values(state: AgentState, images, states, tasks, actions, *, config, target: bool = False):
  """Q (num_qs, B) of given (B, A) actions, no augmentation (checkpoint selection, AW-BC,
  analysis); for S action sets (S, B, A), Q (num_qs, S, B) from one encoding of the images."""
  critic = common.make_critic(config, train=False)
  params = (state.target_params if target else state.params)["critic"]
  stats = (state.target_batch_stats if target else state.batch_stats)["critic"]
  images = jnp.asarray(images, jnp.float32) / 255.0
  if actions.ndim == 3:
    embeddings, _ = common.apply(critic, params, stats, images, method=type(critic).encode)
    return _decode(critic, params, stats, embeddings, tasks, actions,
                   common.critic_states(config, states), config)
  q, _ = common.apply(critic, params, stats, images, tasks, actions,
                      common.critic_states(config, states))
  return q
