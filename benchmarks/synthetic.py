"""Random but realistic learner batches for the throughput benchmarks (no flags, no jax)."""

from __future__ import annotations

import numpy as np

from ptr_jax.types import Batch


def random_batch(rng: np.random.Generator, batch_size: int, image_size: int,
                 num_tasks: int = 16) -> Batch:
  """uint8 images, rewards {-1, +10} on about 10% of rows, about 10% terminal rows."""
  shape = (batch_size, image_size, image_size, 3)
  return Batch(
      images=rng.integers(0, 256, shape, dtype=np.uint8),
      states=rng.normal(size=(batch_size, 7)).astype(np.float32),
      actions=rng.uniform(-1, 1, (batch_size, 7)).astype(np.float32),
      rewards=np.where(rng.random(batch_size) < 0.1, 10.0, -1.0).astype(np.float32),
      masks=(rng.random(batch_size) > 0.1).astype(np.float32),
      next_images=rng.integers(0, 256, shape, dtype=np.uint8),
      next_states=rng.normal(size=(batch_size, 7)).astype(np.float32),
      tasks=np.eye(num_tasks, dtype=np.float32)[rng.integers(0, num_tasks, batch_size)])
