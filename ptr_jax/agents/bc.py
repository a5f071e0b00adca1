"""The behaviour-cloning baselines as pure functions over `AgentState`, one trainer for all:

  policy.kind = deterministic   BC finetune / joint / target-only: weighted MSE, dropout 0.4
  policy.kind = autoregressive  autoregressive BC: cross-entropy over 100 bins per dimension
  policy.kind = gaussian        Gaussian BC: negative log-likelihood of the tanh-Gaussian
  awbc.enabled                  advantage-weighted BC: each sample weighted by
                                exp((Q(s,a) - max_a' Q(s,a')) / beta) from a frozen PTR agent

The frozen agent (critic + policy of a fine-tuned PTR run, built from `config.awbc.agent`) only
scores actions: no gradient reaches it and its weights carry none.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ptr_jax.agents import common, losses
from ptr_jax.agents.augment import augment
from ptr_jax.agents.common import AgentState
from ptr_jax.networks import TanhGaussian
from ptr_jax.networks.policies import discretize
from ptr_jax.types import Batch


def _optimizers(config):
  return dict(policy=common.adam(config.optim.policy_lr, config.optim.grad_clip))


def create(config, rng, batch: Batch, frozen_agent: AgentState | None = None) -> AgentState:
  """Initialises the policy. AW-BC needs `frozen_agent`, a CQL state built with
  `config.awbc.agent`."""
  if config.kind != "bc":
    raise ValueError(f"bc.create got an agent config of kind {config.kind!r}")
  if config.awbc.enabled and frozen_agent is None:
    raise ValueError("awbc.enabled needs frozen_agent: the fine-tuned PTR state whose critic "
                     "weights the samples")
  example = common.example_rows(batch)
  action_dim = common.check_action_dim(config, example.actions)
  rng, policy_key, dropout_key = jax.random.split(rng, 3)
  policy = common.make_policy(config, action_dim, train=False)
  init_args = (example.images, example.states, example.tasks)
  if config.policy.kind == "autoregressive":
    init_args += (example.actions,)
  policy_params, policy_stats = common.split_variables(common.init_variables(policy, 
      {"params": policy_key, "dropout": dropout_key}, *init_args))
  params = dict(policy=policy_params)
  frozen = {}
  if config.awbc.enabled:
    frozen = dict(critic=frozen_agent.params["critic"], policy=frozen_agent.params["policy"],
                  critic_stats=frozen_agent.batch_stats["critic"],
                  policy_stats=frozen_agent.batch_stats["policy"])
  return AgentState(step=jnp.zeros((), jnp.int32), rng=rng, params=params,
                    batch_stats=dict(policy=policy_stats),
                    opt_states={"policy": _optimizers(config)["policy"].init(policy_params)},
                    target_params={}, target_batch_stats={}, frozen=frozen)


def _advantage_weights(state: AgentState, batch: Batch, images, key, config):
  """AW-BC weights from the frozen PTR agent, on the un-jittered images of s."""
  frozen_config = config.awbc.agent
  critic = common.make_critic(frozen_config, train=False)
  policy = common.make_policy(frozen_config, config.action_dim, train=False)
  frozen = state.frozen
  embeddings, _ = common.apply(critic, frozen["critic"], frozen["critic_stats"], images,
                               method=type(critic).encode)
  (mean, log_std), _ = common.apply(policy, frozen["policy"], frozen["policy_stats"], images,
                                    batch.states, batch.tasks)
  num_samples = config.awbc.num_sampled_actions
  sampled, _ = TanhGaussian.sample(mean, log_std, key, num_samples)
  actions = jnp.concatenate([batch.actions[None], sampled], axis=0)  # (1 + S, B, A)
  ensemble_axis = not frozen_config.critic.share_encoder
  groups = actions.shape[0]
  states = common.critic_states(frozen_config, batch.states)
  q, _ = common.apply(
      critic, frozen["critic"], frozen["critic_stats"],
      common.tile_rows(embeddings, groups, ensemble_axis=ensemble_axis),
      common.tile_rows(batch.tasks, groups), actions.reshape(-1, actions.shape[-1]),
      None if states is None else common.tile_rows(states, groups), method=type(critic).decode)
  q = q.reshape(q.shape[0], groups, -1).min(axis=0)  # (1 + S, B)
  return losses.advantage_weights(q[0], q[1:], beta=config.awbc.beta,
                                  max_weight=config.awbc.max_weight)


def update(state: AgentState, batch: Batch, *, config) -> tuple[AgentState, dict]:
  """One BC step; returns the new state and scalar metrics."""
  rng, augment_key, dropout_key, weight_key = jax.random.split(state.rng, 4)
  policy = common.make_policy(config, config.action_dim, train=True)
  images = augment(augment_key, batch.images, config.augment)
  if config.awbc.enabled:
    weights = _advantage_weights(state, batch, jnp.asarray(batch.images, jnp.float32) / 255.0,
                                 weight_key, config)
  else:
    weights = jnp.ones(batch.actions.shape[:1], jnp.float32)
  kind = config.policy.kind
  rngs = {"dropout": dropout_key}

  def loss_fn(params):
    stats = state.batch_stats["policy"]
    if kind == "deterministic":
      predicted, new_stats = common.apply(policy, params["policy"], stats, images, batch.states,
                                          batch.tasks, rngs=rngs, update_stats=True)
      loss = losses.weighted_mse(predicted, batch.actions, weights)
      mse = ((predicted - batch.actions) ** 2).mean()
    elif kind == "autoregressive":
      logits, new_stats = common.apply(policy, params["policy"], stats, images, batch.states,
                                       batch.tasks, batch.actions, rngs=rngs, update_stats=True)
      loss = losses.weighted_cross_entropy(logits, discretize(batch.actions, config.policy.num_bins),
                                           weights)
      mse = ((jnp.argmax(logits, -1) - discretize(batch.actions, config.policy.num_bins)) != 0
             ).mean()  # bin error rate
    elif kind == "gaussian":
      (mean, log_std), new_stats = common.apply(policy, params["policy"], stats, images,
                                                batch.states, batch.tasks, rngs=rngs,
                                                update_stats=True)
      loss = -(weights * TanhGaussian.log_prob(mean, log_std, batch.actions)).mean()
      mse = ((TanhGaussian.mode(mean) - batch.actions) ** 2).mean()
    else:
      raise ValueError(f"unknown policy kind {kind!r}")
    return loss, (mse, new_stats)

  (loss, (mse, new_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
  params, opt_states, grad_norms = common.apply_gradients(_optimizers(config), state.params,
                                                          state.opt_states, grads)
  metrics = dict(bc_loss=loss, weight_mean=weights.mean(), grad_norm_policy=grad_norms["policy"])
  metrics["bin_error" if kind == "autoregressive" else "action_mse"] = mse
  return state.replace(step=state.step + 1, rng=rng, params=params,
                       batch_stats=dict(policy=new_stats), opt_states=opt_states), metrics


def sample_actions(state: AgentState, images, states, tasks, rng=None, *, config,
                   deterministic: bool = True):
  """Actions in [-1, 1]^A for uint8 images (B,H,W,3), states (B,7), one-hot tasks (B,N)."""
  policy = common.make_policy(config, config.action_dim, train=False)
  params, stats = state.params["policy"], state.batch_stats["policy"]
  images = jnp.asarray(images, jnp.float32) / 255.0
  kind = config.policy.kind
  if not deterministic and rng is None:
    raise ValueError("sample_actions(deterministic=False) needs an rng key")
  if kind == "deterministic":
    return common.apply(policy, params, stats, images, states, tasks)[0]
  if kind == "autoregressive":
    embeddings, _ = common.apply(policy, params, stats, images, method=type(policy).encode)
    key = rng if rng is not None else jax.random.key(0)
    return common.apply(policy, params, stats, embeddings, states, tasks, key, deterministic,
                        method=type(policy).sample)[0]
  (mean, log_std), _ = common.apply(policy, params, stats, images, states, tasks)
  return TanhGaussian.mode(mean) if deterministic else TanhGaussian.sample(mean, log_std, rng, 1)[0][0]
