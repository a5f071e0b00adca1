"""Image augmentation inside the jitted step, as the PTR authors' code augments: pad-4 random crop
and colour jitter (brightness 0.2, contrast 0.1, saturation 0.1, hue 0.03, each with probability
0.8), independently for s and s'.

Images are float32 in [0, 1], shape (B, H, W, 3); every image draws its own crop offset and jitter.

Why not dm_pix: its colour ops follow tf.image, not these (torchvision's) conventions. Its
brightness adds a delta where this one multiplies by a factor in [1 - x, 1 + x]; its contrast
keeps each channel's own mean where this one scales around one mean over all channels; its
RGB -> HSV picks the hue formula by `value == red`, the comparison `rgb_to_hsv` below avoids
(XLA may compute the max and the channel in different fusions, a 1-ulp difference that sends a
red pixel down the blue formula). What is left, the crop after edge padding (its random_crop,
vmapped over per-image keys), would save three lines for a dependency the GPU machines would
have to carry. tests/test_augment.py pins the conventions here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def random_crop(key, images, padding: int):
  """Edge-pad by `padding` pixels and crop back to (H, W) at a random offset per image."""
  if padding == 0:
    return images
  batch, height, width, _ = images.shape
  padded = jnp.pad(images, ((0, 0), (padding, padding), (padding, padding), (0, 0)), mode="edge")
  offsets = jax.random.randint(key, (batch, 2), 0, 2 * padding + 1)

  def crop(image, offset):
    return jax.lax.dynamic_slice(image, (offset[0], offset[1], 0), (height, width, 3))

  return jax.vmap(crop)(padded, offsets)


def rgb_to_hsv(rgb):
  r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
  value = rgb.max(-1)
  chroma = value - rgb.min(-1)
  safe_chroma = jnp.where(chroma > 0, chroma, 1.0)
  # Branch on channel order, not on `value == r`: XLA may compute max(rgb) and a channel in
  # different fusions, and a 1-ulp difference would send a red pixel down the blue formula.
  hue = jnp.where((r >= g) & (r >= b), ((g - b) / safe_chroma) % 6.0,
                  jnp.where(g >= b, (b - r) / safe_chroma + 2.0, (r - g) / safe_chroma + 4.0))
  hue = jnp.where(chroma > 0, hue / 6.0, 0.0)
  saturation = jnp.where(value > 0, chroma / jnp.where(value > 0, value, 1.0), 0.0)
  return jnp.stack([hue, saturation, value], -1)


def hsv_to_rgb(hsv):
  hue, saturation, value = hsv[..., 0], hsv[..., 1], hsv[..., 2]
  k = (jnp.array([5.0, 3.0, 1.0]) + hue[..., None] * 6.0) % 6.0
  return value[..., None] - value[..., None] * saturation[..., None] * jnp.clip(
      jnp.minimum(k, 4.0 - k), 0.0, 1.0)


def color_jitter(key, images, *, brightness: float, contrast: float, saturation: float, hue: float,
                 probability: float):
  """Random brightness, contrast, saturation and hue changes, each applied with `probability`.

  brightness/contrast/saturation are multiplicative factors drawn from [1 - x, 1 + x]; hue is an
  additive shift in [-x, x] of the hue circle (TF/torchvision conventions).
  """
  batch = images.shape[0]
  keys = jax.random.split(key, 8)
  per_image = lambda k, low, high: jax.random.uniform(k, (batch, 1, 1), minval=low, maxval=high)
  apply = lambda k: jax.random.bernoulli(k, probability, (batch, 1, 1))

  x = images
  if brightness > 0:
    factor = per_image(keys[0], 1 - brightness, 1 + brightness)
    x = jnp.where(apply(keys[1])[..., None], x * factor[..., None], x)
  if contrast > 0:
    factor = per_image(keys[2], 1 - contrast, 1 + contrast)[..., None]
    mean = x.mean(axis=(1, 2, 3), keepdims=True)
    x = jnp.where(apply(keys[3])[..., None], (x - mean) * factor + mean, x)
  x = jnp.clip(x, 0.0, 1.0)
  if saturation > 0 or hue > 0:
    hsv = rgb_to_hsv(x)
    if saturation > 0:
      factor = per_image(keys[4], 1 - saturation, 1 + saturation)
      hsv = hsv.at[..., 1].set(jnp.where(apply(keys[5]), jnp.clip(hsv[..., 1] * factor, 0, 1),
                                         hsv[..., 1]))
    if hue > 0:
      shift = per_image(keys[6], -hue, hue)
      hsv = hsv.at[..., 0].set(jnp.where(apply(keys[7]), (hsv[..., 0] + shift) % 1.0, hsv[..., 0]))
    x = hsv_to_rgb(hsv)
  return jnp.clip(x, 0.0, 1.0)


def augment(key, images_uint8, config):
  """uint8 (B,H,W,3) -> augmented float32 in [0, 1] (identity when `config.enabled` is False)."""
  images = images_uint8.astype(jnp.float32) / 255.0
  if not config.enabled:
    return images
  crop_key, jitter_key = jax.random.split(key)
  images = random_crop(crop_key, images, config.crop_padding)
  return color_jitter(jitter_key, images, brightness=config.brightness, contrast=config.contrast,
                      saturation=config.saturation, hue=config.hue,
                      probability=config.jitter_probability)
