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
