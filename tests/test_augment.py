"""On-device augmentation: crops, colour jitter and its HSV conversions."""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from ptr_jax.agents import augment


def test_hsv_round_trip_and_pure_colours():
  rgb = jax.random.uniform(jax.random.key(0), (64, 3))
  back = augment.hsv_to_rgb(augment.rgb_to_hsv(rgb))
  np.testing.assert_allclose(np.asarray(back), np.asarray(rgb), atol=1e-5)
  hsv = augment.rgb_to_hsv(jnp.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0.5, 0.5, 0.5]]))
  np.testing.assert_allclose(np.asarray(hsv[:, 0]), [0.0, 1 / 3, 2 / 3, 0.0], atol=1e-6)
  np.testing.assert_allclose(np.asarray(hsv[:, 1]), [1, 1, 1, 0], atol=1e-6)


def test_random_crop_shifts_each_image_within_the_padding():
  images = jnp.broadcast_to(jnp.arange(16.0)[None, :, None, None], (32, 16, 16, 3))
  cropped = augment.random_crop(jax.random.key(1), images, 4)
  assert cropped.shape == images.shape
  shifts = np.asarray(cropped[:, 8, 8, 0] - images[:, 8, 8, 0])
  assert np.abs(shifts).max() <= 4 and len(set(shifts.tolist())) > 1


def test_jitter_is_identity_with_zero_probability_and_bounded_otherwise():
  images = jax.random.uniform(jax.random.key(2), (8, 8, 8, 3))
  kwargs = dict(brightness=0.2, contrast=0.1, saturation=0.1, hue=0.03)
  same = augment.color_jitter(jax.random.key(3), images, probability=0.0, **kwargs)
  np.testing.assert_allclose(np.asarray(same), np.asarray(images), atol=1e-5)
  changed = augment.color_jitter(jax.random.key(3), images, probability=1.0, **kwargs)
  assert 0 < float(jnp.abs(changed - images).max()) < 0.5
  assert float(changed.min()) >= 0 and float(changed.max()) <= 1


def test_augment_disabled_only_rescales():
  config = ml_collections.ConfigDict(dict(enabled=False))
  images = np.full((2, 4, 4, 3), 255, np.uint8)
  np.testing.assert_allclose(np.asarray(augment.augment(jax.random.key(0), images, config)), 1.0)


# The statistics below pin the augmentation's conventions, which dm_pix's do not share (see
# augment.py): brightness multiplies, contrast scales around one mean over all channels, each
# image draws its own factors, and each change applies to an image with `probability`.
_JITTER_OFF = dict(brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0)


def _assert_one_value_per_image(values, **tolerance):
  values = np.asarray(values).reshape(len(values), -1)
  np.testing.assert_allclose(values, np.broadcast_to(values[:, :1], values.shape), **tolerance)


def test_random_crop_is_an_edge_padded_shift_drawn_uniformly_per_image():
  rows = jnp.broadcast_to(jnp.arange(16.0)[None, :, None, None], (512, 16, 16, 3))
  images = rows + 100 * jnp.arange(16.0)[None, None, :, None]  # pixel (i, j) = i + 100 j
  cropped = np.asarray(augment.random_crop(jax.random.key(4), images, 4))
  padded = np.pad(np.asarray(images), ((0, 0), (4, 4), (4, 4), (0, 0)), mode="edge")
  dy = (cropped[:, 8, 8, 0] % 100 - 8).astype(int)
  dx = (cropped[:, 8, 8, 0] // 100 - 8).astype(int)
  for n in range(0, 512, 37):  # every crop is the edge-padded image at its offset
    np.testing.assert_array_equal(cropped[n], padded[n, 4 + dy[n]:20 + dy[n], 4 + dx[n]:20 + dx[n]])
  for shifts in (dy, dx):
    assert sorted(set(shifts.tolist())) == list(range(-4, 5))
    assert abs(shifts.mean()) < 0.4  # uniform over -4..4 (std 2.6, 512 draws)


def test_brightness_multiplies_each_image_by_its_own_factor():
  images = jax.random.uniform(jax.random.key(5), (512, 4, 4, 3), minval=0.2, maxval=0.6)
  changed = augment.color_jitter(jax.random.key(6), images, probability=0.8,
                                 **{**_JITTER_OFF, "brightness": 0.2})
  ratio = np.asarray(changed / images).reshape(512, -1)
  _assert_one_value_per_image(ratio, rtol=1e-5)
  factor = ratio[:, 0]
  applied = np.abs(factor - 1) > 1e-6
  assert 0.74 < applied.mean() < 0.86  # probability 0.8
  assert factor.min() >= 0.8 - 1e-6 and factor.max() <= 1.2 + 1e-6
  assert factor[applied].min() < 0.82 and factor[applied].max() > 1.18  # uniform on [0.8, 1.2]
  assert abs(factor[applied].mean() - 1.0) < 0.015


def test_contrast_scales_around_one_mean_over_all_channels():
  images = jax.random.uniform(jax.random.key(7), (256, 4, 4, 3), minval=0.3, maxval=0.7)
  changed = np.asarray(augment.color_jitter(jax.random.key(8), images, probability=1.0,
                                            **{**_JITTER_OFF, "contrast": 0.1}))
  images = np.asarray(images)
  mean = images.mean(axis=(1, 2, 3), keepdims=True)
  np.testing.assert_allclose(changed.mean(axis=(1, 2, 3), keepdims=True), mean, atol=1e-5)
  centred, scaled = images - mean, changed - mean
  factor = (centred * scaled).sum(axis=(1, 2, 3), keepdims=True) / (centred**2).sum(
      axis=(1, 2, 3), keepdims=True)  # one factor per image fits every pixel and channel
  np.testing.assert_allclose(scaled, factor * centred, atol=1e-5)
  assert factor.min() >= 0.9 - 1e-5 and factor.max() <= 1.1 + 1e-5
  # Not per channel (tf.image / dm_pix adjust_contrast keep each channel's own mean).
  channel_means = changed.mean(axis=(1, 2)) - images.mean(axis=(1, 2))
  assert np.abs(channel_means).max() > 1e-3


def test_saturation_and_hue_change_only_their_hsv_channel():
  images = jax.random.uniform(jax.random.key(9), (256, 4, 4, 3), minval=0.1, maxval=0.9)
  hsv = np.asarray(augment.rgb_to_hsv(images))
  saturated = np.asarray(augment.rgb_to_hsv(augment.color_jitter(
      jax.random.key(10), images, probability=1.0, **{**_JITTER_OFF, "saturation": 0.1})))
  np.testing.assert_allclose(saturated[..., 2], hsv[..., 2], atol=1e-5)
  factor = (saturated[..., 1] / hsv[..., 1]).reshape(256, -1)
  unclipped = (hsv[..., 1] * 1.1 < 1).reshape(256, -1)
  _assert_one_value_per_image(np.where(unclipped, factor, factor[:, :1]), rtol=1e-3)
  assert factor.min() >= 0.9 - 1e-3 and factor.max() <= 1.1 + 1e-3
  shifted = np.asarray(augment.rgb_to_hsv(augment.color_jitter(
      jax.random.key(11), images, probability=1.0, **{**_JITTER_OFF, "hue": 0.03})))
  np.testing.assert_allclose(shifted[..., 1:], hsv[..., 1:], atol=1e-4)
  shift = ((shifted[..., 0] - hsv[..., 0] + 0.5) % 1.0 - 0.5).reshape(256, -1)
  _assert_one_value_per_image(shift, atol=1e-4)
  assert np.abs(shift).max() <= 0.03 + 1e-4 and np.abs(shift).max() > 0.025
