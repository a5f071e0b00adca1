"""Image encoders: ResNet v1 (18/34/50), a small 3-layer conv net and IMPALA, plus the poolings.

Every encoder maps float images in [0, 1], shape (B, H, W, 3), to a flat embedding (B, embed_dim)
through backbone -> pooling -> Dense + LayerNorm + tanh (paper Fig. 2, App. D).

`train` is a module attribute rather than a call argument so that the modules can be lifted with
`nn.vmap` over arrays only; it only matters for BatchNorm (the ablation), whose statistics live in
the `batch_stats` collection.
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import flax.linen as nn
import jax.numpy as jnp

Dtype = Any

RESNET_LAYOUTS = {
    # name: (blocks per stage, block kind)
    "resnet18": ((2, 2, 2, 2), "basic"),
    "resnet34": ((3, 4, 6, 3), "basic"),
    "resnet50": ((3, 4, 6, 3), "bottleneck"),
}
NORMS = ("group", "batch", "layer", "none")
POOLINGS = ("spatial_learned", "spatial_softmax", "avg")


def make_norm(norm: str, *, num_groups: int, train: bool, dtype: Dtype, name: str | None = None):
  """A normalisation layer factory for `norm` in NORMS."""
  if norm == "group":
    return nn.GroupNorm(num_groups=num_groups, dtype=dtype, name=name)
  if norm == "batch":
    return nn.BatchNorm(use_running_average=not train, momentum=0.9, dtype=dtype, name=name)
  if norm == "layer":
    return nn.LayerNorm(dtype=dtype, name=name)
  if norm == "none":
    return lambda x: x
  raise ValueError(f"unknown norm {norm!r}; expected one of {NORMS}")


class _ResidualBlock(nn.Module):
  """What ResNet v1's two block types share: their fields and their norm and conv factories."""

  filters: int
  strides: int
  norm: str
  num_groups: int
  train: bool
  dtype: Dtype

  def layers(self):
    """(norm, conv): partials that build this block's normalisation and bias-free conv layers."""
    norm = functools.partial(make_norm, self.norm, num_groups=self.num_groups, train=self.train,
                             dtype=self.dtype)
    return norm, functools.partial(nn.Conv, use_bias=False, dtype=self.dtype)


class BasicBlock(_ResidualBlock):
  """ResNet v1 basic block: two 3x3 convs, projection shortcut when the shape changes."""

  @nn.compact
  def __call__(self, x):
    norm, conv = self.layers()
    residual = x
    y = conv(self.filters, (3, 3), strides=self.strides, name="conv1")(x)
    y = nn.relu(norm(name="norm1")(y))
    y = conv(self.filters, (3, 3), name="conv2")(y)
    y = norm(name="norm2")(y)
    if residual.shape != y.shape:
      residual = conv(self.filters, (1, 1), strides=self.strides, name="proj")(residual)
      residual = norm(name="proj_norm")(residual)
    return nn.relu(residual + y)


class BottleneckBlock(_ResidualBlock):
  """ResNet v1 bottleneck block (1x1, 3x3, 1x1 with 4x expansion)."""

  @nn.compact
  def __call__(self, x):
    norm, conv = self.layers()
    residual = x
    y = nn.relu(norm(name="norm1")(conv(self.filters, (1, 1), name="conv1")(x)))
    y = conv(self.filters, (3, 3), strides=self.strides, name="conv2")(y)
    y = nn.relu(norm(name="norm2")(y))
    y = norm(name="norm3")(conv(self.filters * 4, (1, 1), name="conv3")(y))
    if residual.shape != y.shape:
      residual = conv(self.filters * 4, (1, 1), strides=self.strides, name="proj")(residual)
      residual = norm(name="proj_norm")(residual)
    return nn.relu(residual + y)


class ResNetBackbone(nn.Module):
  """ResNet v1 feature extractor: stem 7x7/2 + 3x3/2 max-pool, then four stages.

  `stage_strides` defaults to (2, 1, 1, 1) [authors' layout: only the first stage after the stem
  downsamples], so a 128x128 input gives a 16x16 map with 512 (basic) or 2048 (bottleneck) channels.
  """

  stage_sizes: Sequence[int]
  block: str = "basic"
  num_filters: int = 64
  stage_strides: Sequence[int] = (2, 1, 1, 1)
  norm: str = "group"
  num_groups: int = 4
  train: bool = False
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    if len(self.stage_strides) != len(self.stage_sizes):
      raise ValueError(f"stage_strides {tuple(self.stage_strides)} must have one entry per stage "
                       f"{tuple(self.stage_sizes)}")
    block_cls = {"basic": BasicBlock, "bottleneck": BottleneckBlock}[self.block]
    x = nn.Conv(self.num_filters, (7, 7), strides=2, padding=[(3, 3), (3, 3)], use_bias=False,
                dtype=self.dtype, name="stem_conv")(x)
    x = make_norm(self.norm, num_groups=self.num_groups, train=self.train, dtype=self.dtype,
                  name="stem_norm")(x)
    x = nn.max_pool(nn.relu(x), (3, 3), strides=(2, 2), padding="SAME")
    for stage, (num_blocks, stride) in enumerate(zip(self.stage_sizes, self.stage_strides)):
      for block in range(num_blocks):
        x = block_cls(self.num_filters * 2**stage, strides=stride if block == 0 else 1,
                      norm=self.norm, num_groups=self.num_groups, train=self.train,
                      dtype=self.dtype, name=f"stage{stage}_block{block}")(x)
    return x


class SmallConvBackbone(nn.Module):
  """Three conv layers, each followed by the chosen norm (the small encoder of the capacity
  study)."""

  features: Sequence[int] = (32, 64, 64)
  strides: Sequence[int] = (2, 2, 1)
  norm: str = "group"
  num_groups: int = 4
  train: bool = False
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    for i, (features, stride) in enumerate(zip(self.features, self.strides)):
      x = nn.Conv(features, (3, 3), strides=stride, dtype=self.dtype, name=f"conv{i}")(x)
      x = make_norm(self.norm, num_groups=self.num_groups, train=self.train, dtype=self.dtype,
                    name=f"norm{i}")(x)
      x = nn.relu(x)
    return x


class ImpalaBackbone(nn.Module):
  """IMPALA CNN: per stage a conv, a 3x3/2 max-pool and two residual blocks."""

  stage_features: Sequence[int] = (16, 32, 32)
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x):
    conv = functools.partial(nn.Conv, kernel_size=(3, 3), dtype=self.dtype)
    for stage, features in enumerate(self.stage_features):
      x = conv(features, name=f"stage{stage}_conv")(x)
      x = nn.max_pool(x, (3, 3), strides=(2, 2), padding="SAME")
      for block in range(2):
        y = conv(features, name=f"stage{stage}_res{block}_a")(nn.relu(x))
        y = conv(features, name=f"stage{stage}_res{block}_b")(nn.relu(y))
        x = x + y
    return nn.relu(x)


class SpatialLearnedEmbeddings(nn.Module):
  """Learned spatial embedding (paper App. D): features (B,H,W,C) * kernel (H,W,C,K), summed over
  H and W, giving (B, C*K). Keeps where things are, unlike average pooling."""

  num_features: int = 8

  @nn.compact
  def __call__(self, features):
    _, height, width, channels = features.shape
    kernel = self.param("kernel", nn.initializers.lecun_normal(),
                        (height, width, channels, self.num_features))
    pooled = jnp.einsum("bhwc,hwck->bck", features, kernel.astype(features.dtype))
    return pooled.reshape(features.shape[0], channels * self.num_features)


class SpatialSoftmax(nn.Module):
  """Spatial soft-argmax: per channel the expected (x, y) under a softmax over positions -> (B, 2C)."""

  @nn.compact
  def __call__(self, features):
    batch, height, width, channels = features.shape
    temperature = self.param("temperature", nn.initializers.ones, ())
    logits = features.reshape(batch, height * width, channels).astype(jnp.float32) / temperature
    attention = nn.softmax(logits, axis=1)  # (B, H*W, C)
    ys, xs = jnp.meshgrid(jnp.linspace(-1, 1, height), jnp.linspace(-1, 1, width), indexing="ij")
    expected_x = jnp.einsum("bpc,p->bc", attention, xs.reshape(-1))
    expected_y = jnp.einsum("bpc,p->bc", attention, ys.reshape(-1))
    return jnp.concatenate([expected_x, expected_y], axis=-1).astype(features.dtype)


class ImageEncoder(nn.Module):
  """backbone -> pooling -> Dense(embed_dim) + LayerNorm + tanh.  (B,H,W,3) in [0,1] -> (B, D).

  architecture: resnet18 | resnet34 | resnet50 | small_conv | impala. num_filters and
  stage_strides shape the ResNets only (small_conv: 32, 64 and 64 filters). num_spatial_features
  = 0 picks the authors' K (8 for ResNet-18/34, 4 for ResNet-50).
  """

  architecture: str = "resnet34"
  norm: str = "group"
  num_groups: int = 4
  num_filters: int = 64
  stage_strides: Sequence[int] = (2, 1, 1, 1)
  pooling: str = "spatial_learned"
  num_spatial_features: int = 0
  embed_dim: int = 256
  train: bool = False
  dtype: Dtype = jnp.float32

  def _backbone(self) -> nn.Module:
    if self.norm not in NORMS:
      raise ValueError(f"unknown norm {self.norm!r}; expected one of {NORMS}")
    if self.architecture in RESNET_LAYOUTS:
      stage_sizes, block = RESNET_LAYOUTS[self.architecture]
      return ResNetBackbone(stage_sizes=stage_sizes, block=block, num_filters=self.num_filters,
                            stage_strides=tuple(self.stage_strides), norm=self.norm,
                            num_groups=self.num_groups, train=self.train, dtype=self.dtype,
                            name="backbone")
    if self.architecture == "small_conv":
      return SmallConvBackbone(norm=self.norm, num_groups=self.num_groups, train=self.train,
                               dtype=self.dtype, name="backbone")
    if self.architecture == "impala":
      return ImpalaBackbone(dtype=self.dtype, name="backbone")
    raise ValueError(f"unknown encoder {self.architecture!r}; expected one of "
                     f"{sorted(RESNET_LAYOUTS) + ['small_conv', 'impala']}")

  @nn.compact
  def __call__(self, images):
    x = (images.astype(self.dtype) - 0.5) * 2.0
    features = self._backbone()(x)
    if self.pooling == "spatial_learned":
      num_features = self.num_spatial_features or (4 if self.architecture == "resnet50" else 8)
      pooled = SpatialLearnedEmbeddings(num_features, name="spatial_embedding")(features)
    elif self.pooling == "spatial_softmax":
      pooled = SpatialSoftmax(name="spatial_softmax")(features)
    elif self.pooling == "avg":
      pooled = features.mean(axis=(1, 2))
    else:
      raise ValueError(f"unknown pooling {self.pooling!r}; expected one of {POOLINGS}")
    x = nn.Dense(self.embed_dim, dtype=self.dtype, name="bottleneck")(pooled)
    x = nn.LayerNorm(dtype=self.dtype, name="bottleneck_norm")(x)
    return jnp.tanh(x).astype(jnp.float32)


def encoder_kwargs(config) -> dict:
  """ImageEncoder fields from an encoder config dict (see `ptr_jax.agents.configs`)."""
  return dict(architecture=config.architecture, norm=config.norm, num_groups=config.num_groups,
              num_filters=config.num_filters, stage_strides=tuple(config.stage_strides),
              pooling=config.pooling, num_spatial_features=config.num_spatial_features,
              embed_dim=config.embed_dim)
