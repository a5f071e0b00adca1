"""Loss functions of PTR and its baselines, as pure functions of arrays.

Q arrays carry the critic ensemble on axis 0: (num_qs, ...). The losses return a scalar, except
`critic_loss`, which returns (loss, info); `td_target` and `advantage_weights` return arrays and
`cql_gap` returns (gaps, ood).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def td_target(rewards, masks, next_q, next_log_probs, temperature, *, discount: float,
              backup: str, value_range: tuple[float, ...] = ()):
  """Bellman target y = r + gamma * mask * V(s'), no gradient, clipped to `value_range`
  (lo, hi) unless it is empty: the returns the rewards allow, e.g. (r_min / (1 - gamma), r_max)
  for rewards in [r_min, r_max] whose r_max steps are terminal.

  next_q: (num_qs, S, B) target-critic values of S actions sampled from pi(.|s');
  next_log_probs: (S, B). V(s') takes the min over critics, then over the S samples:
    max      -> max_j min_i Q_i(s', a_j)             [authors' max-Q backup]
    mean     -> mean_j min_i Q_i(s', a_j)
    entropy  -> mean_j (min_i Q_i(s', a_j) - temperature * log pi(a_j|s'))   [SAC]
  """
  q = next_q.min(axis=0)
  if backup == "max":
    value = q.max(axis=0)
  elif backup == "mean":
    value = q.mean(axis=0)
  elif backup == "entropy":
    value = (q - temperature * next_log_probs).mean(axis=0)
  else:
    raise ValueError(f"unknown backup {backup!r}; expected max|mean|entropy")
  target = rewards + discount * masks * value
  if value_range:
    if len(value_range) != 2 or value_range[0] > value_range[1]:
      raise ValueError(f"cql.target_q_range must be () or (lo, hi) with lo <= hi, got "
                       f"{value_range!r}")
    target = jnp.clip(target, *value_range)
  return jax.lax.stop_gradient(target)


def cql_gap(q_data, q_uniform, q_policy, policy_log_probs, action_dim: int, *,
            importance_sampling: bool, temperature: float):
  """The CQL(H) regulariser per critic (Kumar et al. 2020, Eq. 4; PTR Sec. 4.1):

    temperature * logsumexp_j(Q(s, a_j) / temperature) - Q(s, a_data), averaged over the batch,

  with a_j the uniform and policy samples. With importance sampling the log-sum-exp estimates
  log integral exp(Q) da, so each sample is divided by its proposal density: Q - log U for
  uniform samples on [-1, 1]^A (log U = -A log 2) and Q - log pi(a|s) for policy samples.

  q_data (num_qs, B); q_uniform (num_qs, Su, B); q_policy (num_qs, Sp, B);
  policy_log_probs (Sp, B). Returns (num_qs,) gaps and the out-of-distribution values (num_qs, B).
  """
  if importance_sampling:
    q_uniform = q_uniform + action_dim * jnp.log(2.0)
    q_policy = q_policy - jax.lax.stop_gradient(policy_log_probs)[None]
  samples = jnp.concatenate([q_uniform, q_policy], axis=1)
  ood = temperature * jax.nn.logsumexp(samples / temperature, axis=1)
  return (ood - q_data).mean(axis=-1), ood


def critic_loss(q_data, target_q, gap, alpha):
  """Sum over critics of (mean squared Bellman error + alpha * CQL gap).

  q_data (num_qs, B), target_q (B,), gap (num_qs,), alpha a scalar (no gradient).
  Summing (rather than averaging) over critics gives each critic the gradient it would get alone.
  """
  bellman = ((q_data - target_q[None]) ** 2).mean(axis=-1)
  return (bellman + alpha * gap).sum(), dict(bellman=bellman.mean())


def actor_loss(q_policy, log_probs, temperature):
  """SAC actor loss: E[temperature * log pi(a|s) - min_i Q_i(s, a)], a ~ pi reparameterised.

  q_policy (num_qs, B) with the critic held fixed; log_probs (B,); temperature without gradient.
  """
  return (temperature * log_probs - q_policy.min(axis=0)).mean()


def temperature_loss(log_temperature, log_probs, target_entropy: float):
  """Entropy temperature tuning: minimise -temperature * (log pi + target_entropy), so the
  temperature grows when the policy's entropy falls below the target (-|A|)."""
  temperature = jnp.exp(log_temperature)
  return -(temperature * jax.lax.stop_gradient(log_probs + target_entropy)).mean()


def lagrange_loss(log_alpha, gap, target_action_gap: float):
  """Lagrangian CQL: alpha' grows while the CQL gap exceeds `target_action_gap`."""
  alpha = jnp.exp(log_alpha)
  return -(alpha * (jax.lax.stop_gradient(gap) - target_action_gap)).sum()


def weighted_mse(predicted, actions, weights):
  """BC loss: mean over the batch of weights * ||pi(s) - a||^2. (B, A), (B, A), (B,)."""
  return (weights * ((predicted - actions) ** 2).sum(-1)).mean()


def weighted_cross_entropy(logits, targets, weights):
  """Autoregressive BC: -mean_b w_b sum_d log p(bin_bd). logits (B, A, bins), targets (B, A)."""
  log_probs = jax.nn.log_softmax(logits, axis=-1)
  picked = jnp.take_along_axis(log_probs, targets[..., None], axis=-1)[..., 0]
  return -(weights * picked.sum(-1)).mean()


def advantage_weights(q_data, q_samples, *, beta: float, max_weight: float):
  """AW-BC weights exp((Q(s,a) - max_a' Q(s,a')) / beta), clipped to max_weight, no gradient.

  q_data (B,), q_samples (S, B); the max runs over the data action and the samples.
  """
  best = jnp.maximum(q_samples.max(axis=0), q_data)
  weights = jnp.minimum(jnp.exp((q_data - best) / beta), max_weight)
  return jax.lax.stop_gradient(weights)
