"""The PTR critic: image encoder + an MLP decoder that sees the action at every layer.

`CriticEnsemble` stacks `num_qs` critics along a leading axis with `nn.vmap` (split param rngs), so
Q has shape (num_qs, batch) and the ensemble min is `min(axis=0)`. By default the encoder and the
decoder head are each vmapped (independent encoders, as the paper states; the same as vmapping
`Critic`, encoder and head together); `share_encoder=True` keeps one encoder outside the vmap and
vmaps only the decoder heads (the authors' layout).

Encoding and decoding are separate methods so that an update step encodes each image once and
evaluates many actions on the same embedding (tile embeddings, never images).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import flax.linen as nn
import jax.numpy as jnp

from ptr_jax.networks.encoders import ImageEncoder

Dtype = Any


class CriticHead(nn.Module):
  """Q(embedding, task, action) -> scalar, shape (M,).

  The task one-hot (and optionally the proprio state) enters at the input; the action is
  concatenated to the input of every hidden layer and of the output layer
  (`action_every_layer=False`: the input only). `embedding_every_layer` also re-concatenates the
  image embedding [as the authors' code does].
  """

  hidden_dims: Sequence[int] = (256, 256, 256)
  action_every_layer: bool = True
  embedding_every_layer: bool = False
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, embeddings, tasks, actions, states=None):
    inputs = [embeddings, tasks] if states is None else [embeddings, tasks, states]
    x = jnp.concatenate(inputs + [actions], axis=-1)
    for i, width in enumerate(self.hidden_dims):
      if i > 0:
        extra = ([actions] if self.action_every_layer else []) + (
            [embeddings] if self.embedding_every_layer else [])
        x = jnp.concatenate([x] + extra, axis=-1)
      x = nn.relu(nn.Dense(width, dtype=self.dtype, name=f"dense{i}")(x))
    if self.action_every_layer:
      x = jnp.concatenate([x, actions], axis=-1)
    return nn.Dense(1, dtype=self.dtype, name="q")(x)[..., 0].astype(jnp.float32)


def _ensemble(module_cls, num_qs: int, in_axes):
  return nn.vmap(module_cls, variable_axes={"params": 0, "batch_stats": 0},
                 split_rngs={"params": True, "dropout": True}, in_axes=in_axes, out_axes=0,
                 axis_size=num_qs)


class Critic(nn.Module):
  """One Q-function, encoder + head; the unit that `CriticEnsemble` stacks (and a test oracle).

  encoder / head: keyword arguments of `ImageEncoder` / `CriticHead`.
  """

  encoder: Mapping[str, Any]
  head: Mapping[str, Any]

  def setup(self):
    self.image_encoder = ImageEncoder(**self.encoder)
    self.critic_head = CriticHead(**self.head)

  def __call__(self, images, tasks, actions, states=None):
    return self.critic_head(self.image_encoder(images), tasks, actions, states)


class CriticEnsemble(nn.Module):
  """`num_qs` critics stacked on axis 0.

  Params: {"image_encoder": ..., "critic_head": ...}; every leaf has a leading num_qs axis, except
  the encoder's with `share_encoder` (one encoder, outside the vmap).

  encode(images (B,H,W,3) in [0,1]) -> embeddings (num_qs, B, D), or (B, D) with `share_encoder`.
  decode(embeddings, tasks (M,N), actions (M,A), states (M,7) | None) -> Q (num_qs, M); the
    embeddings must have M rows: tile them (not the images) for sampled actions.
  __call__ = decode(encode(images), ...).
  """

  encoder: Mapping[str, Any]
  head: Mapping[str, Any]
  num_qs: int = 2
  share_encoder: bool = False

  def setup(self):
    if self.share_encoder:
      self.image_encoder = ImageEncoder(**self.encoder)
    else:
      self.image_encoder = _ensemble(ImageEncoder, self.num_qs, in_axes=None)(
          **self.encoder)
    embedding_axis = None if self.share_encoder else 0
    self.critic_head = _ensemble(CriticHead, self.num_qs,
                                 in_axes=(embedding_axis, None, None, None))(**self.head)

  def encode(self, images):
    return self.image_encoder(images)

  def decode(self, embeddings, tasks, actions, states=None):
    return self.critic_head(embeddings, tasks, actions, states)

  def __call__(self, images, tasks, actions, states=None):
    return self.decode(self.encode(images), tasks, actions, states)
