"""Policies: tanh-squashed Gaussian (PTR/CQL), deterministic MLP with dropout (BC) and an
autoregressive policy over discretised action dimensions (autoregressive BC).

Each policy has its own image encoder. All act in the normalised action space [-1, 1]^A. Like the
critic, each policy separates `encode(images)` from its head so that an update encodes each image
once and draws many actions from one embedding.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from ptr_jax.networks.encoders import ImageEncoder

Dtype = Any


class MLP(nn.Module):
  hidden_dims: Sequence[int]
  dropout_rate: float = 0.0
  train: bool = False
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    for i, width in enumerate(self.hidden_dims):
      x = nn.relu(nn.Dense(width, dtype=self.dtype, name=f"dense{i}")(x))
      if self.dropout_rate > 0:
        x = nn.Dropout(self.dropout_rate, deterministic=not self.train)(x)
    return x


def _policy_inputs(embeddings, states, tasks, use_states: bool):
  return jnp.concatenate([embeddings, states, tasks] if use_states else [embeddings, tasks], -1)


class TanhGaussian:
  """Helpers for a Gaussian squashed by tanh, parameterised by (mean, log_std) of shape (B, A)."""

  @staticmethod
  def sample(mean, log_std, key, num_samples: int):
    """Reparameterised samples: actions (S, B, A) in (-1, 1) and their log-densities (S, B)."""
    noise = jax.random.normal(key, (num_samples,) + mean.shape, mean.dtype)
    pre_tanh = mean + jnp.exp(log_std) * noise
    return jnp.tanh(pre_tanh), TanhGaussian._log_prob(mean, log_std, pre_tanh, noise)

  @staticmethod
  def _log_prob(mean, log_std, pre_tanh, noise):
    gaussian = -0.5 * noise**2 - log_std - 0.5 * jnp.log(2 * jnp.pi)
    # log|d tanh(u)/du| = log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|.
    log_det = 2.0 * (jnp.log(2.0) - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh))
    return (gaussian - log_det).sum(-1)

  @staticmethod
  def log_prob(mean, log_std, actions, eps: float = 1e-6):
    """log pi(a) for actions (..., B, A) in (-1, 1); clipped away from +-1 for stability."""
    pre_tanh = jnp.arctanh(jnp.clip(actions, -1 + eps, 1 - eps))
    noise = (pre_tanh - mean) / jnp.exp(log_std)
    return TanhGaussian._log_prob(mean, log_std, pre_tanh, noise)

  @staticmethod
  def mode(mean):
    return jnp.tanh(mean)


class GaussianPolicy(nn.Module):
  """pi(a | image, state, task): MLP on (embedding, state, task) -> tanh-squashed Gaussian.

  __call__ / head return (mean, log_std), each (B, A), log_std clipped to
  [log_std_min, log_std_max].
  """

  encoder: Mapping[str, Any]
  action_dim: int
  hidden_dims: Sequence[int] = (256, 256, 256)
  log_std_min: float = -5.0
  log_std_max: float = 2.0
  use_states: bool = True
  dtype: Dtype = jnp.float32

  def setup(self):
    self.image_encoder = ImageEncoder(**self.encoder)
    self.trunk = MLP(self.hidden_dims, dtype=self.dtype)
    self.mean_layer = nn.Dense(self.action_dim)
    self.log_std_layer = nn.Dense(self.action_dim)

  def encode(self, images):
    return self.image_encoder(images)

  def head(self, embeddings, states, tasks):
    x = self.trunk(_policy_inputs(embeddings, states, tasks, self.use_states)).astype(jnp.float32)
    log_std = jnp.clip(self.log_std_layer(x), self.log_std_min, self.log_std_max)
    return self.mean_layer(x), log_std

  def __call__(self, images, states, tasks):
    return self.head(self.encode(images), states, tasks)


class DeterministicPolicy(nn.Module):
  """a = tanh(MLP(embedding, state, task)), with dropout after every hidden layer (BC baseline)."""

  encoder: Mapping[str, Any]
  action_dim: int
  hidden_dims: Sequence[int] = (256, 256, 256)
  dropout_rate: float = 0.4
  use_states: bool = True
  train: bool = False
  dtype: Dtype = jnp.float32

  def setup(self):
    self.image_encoder = ImageEncoder(**self.encoder)
    self.trunk = MLP(self.hidden_dims, self.dropout_rate, train=self.train, dtype=self.dtype)
    self.action_layer = nn.Dense(self.action_dim)

  def encode(self, images):
    return self.image_encoder(images)

  def head(self, embeddings, states, tasks):
    x = self.trunk(_policy_inputs(embeddings, states, tasks, self.use_states))
    return jnp.tanh(self.action_layer(x.astype(jnp.float32)))

  def __call__(self, images, states, tasks):
    return self.head(self.encode(images), states, tasks)


def action_bins(num_bins: int):
  """Centres of `num_bins` equal bins tiling [-1, 1], shape (num_bins,)."""
  edges = jnp.linspace(-1.0, 1.0, num_bins + 1)
  return 0.5 * (edges[:-1] + edges[1:])


def discretize(actions, num_bins: int):
  """Bin index of each action component: (..., A) floats in [-1, 1] -> (..., A) int32."""
  index = jnp.floor((jnp.clip(actions, -1.0, 1.0) + 1.0) * 0.5 * num_bins).astype(jnp.int32)
  return jnp.clip(index, 0, num_bins - 1)


class AutoregressivePolicy(nn.Module):
  """p(a | o) = prod_d p(a_d | o, a_<d), each factor a softmax over `num_bins` bins.

  A shared trunk embeds (embedding, state, task); one MLP, told which dimension it predicts by a
  one-hot, reads the trunk features and the bin centres of the earlier dimensions (later ones are
  masked to zero) and outputs the logits of dimension d.
  logits(embeddings, states, tasks, actions (B, A)) -> (B, A, num_bins) with teacher forcing.
  """

  encoder: Mapping[str, Any]
  action_dim: int
  hidden_dims: Sequence[int] = (256, 256, 256)
  num_bins: int = 100
  dropout_rate: float = 0.0
  use_states: bool = True
  train: bool = False
  dtype: Dtype = jnp.float32

  def setup(self):
    self.image_encoder = ImageEncoder(**self.encoder)
    self.trunk = MLP(self.hidden_dims[:1], self.dropout_rate, train=self.train, dtype=self.dtype)
    self.dim_mlp = MLP(self.hidden_dims[1:], self.dropout_rate, train=self.train, dtype=self.dtype)
    self.logits_layer = nn.Dense(self.num_bins)

  def encode(self, images):
    return self.image_encoder(images)

  def _dimension_logits(self, features, previous, dims):
    """features (B, F), previous (B, K, A) masked earlier-dim values, dims (K,) -> (B, K, bins)."""
    one_hot = jnp.broadcast_to(jax.nn.one_hot(dims, self.action_dim),
                               previous.shape[:2] + (self.action_dim,))
    features = jnp.broadcast_to(features[:, None], previous.shape[:2] + features.shape[-1:])
    x = self.dim_mlp(jnp.concatenate([features, previous, one_hot], -1))
    return self.logits_layer(x.astype(jnp.float32))

  def logits(self, embeddings, states, tasks, actions):
    features = self.trunk(_policy_inputs(embeddings, states, tasks, self.use_states))
    centres = action_bins(self.num_bins)[discretize(actions, self.num_bins)]  # (B, A)
    earlier = jnp.tril(jnp.ones((self.action_dim, self.action_dim)), k=-1)  # row d: dims < d
    previous = centres[:, None, :] * earlier[None]  # (B, A, A)
    return self._dimension_logits(features, previous, jnp.arange(self.action_dim))

  def sample(self, embeddings, states, tasks, key, greedy: bool = False):
    """Draws a (B, A) action one dimension at a time (argmax per dimension if greedy)."""
    features = self.trunk(_policy_inputs(embeddings, states, tasks, self.use_states))
    centres = action_bins(self.num_bins)
    actions = jnp.zeros((embeddings.shape[0], self.action_dim), jnp.float32)
    for dim, dim_key in enumerate(jax.random.split(key, self.action_dim)):
      logits = self._dimension_logits(features, actions[:, None, :], jnp.array([dim]))[:, 0]
      index = (jnp.argmax(logits, -1) if greedy else jax.random.categorical(dim_key, logits))
      actions = actions.at[:, dim].set(centres[index])
    return actions

  def __call__(self, images, states, tasks, actions):
    return self.logits(self.encode(images), states, tasks, actions)
