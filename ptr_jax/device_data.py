"""An InMemoryDataset resident on the accelerator, sampled inside jit (no host round trips).

Lives outside `ptr_jax.data` because it needs jax. The arrays are the in-memory dataset's, so
labels, s' indices and one-hot ids are exactly those of the numpy path; only the random rows
differ (jax.random instead of numpy). Memory: one frame per step (128x128x3 uint8 = 48 KiB), e.g.
the 5 bin-sort demos of 80 steps at 64x64 take ~5 MB; 100k bridge steps at 128x128 take 4.9 GB.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ptr_jax.data.memory import InMemoryDataset
from ptr_jax.types import Batch


class DeviceTransitions(NamedTuple):
  """InMemoryDataset arrays as jax arrays (a pytree); N steps, see InMemoryDataset for shapes."""

  images: jax.Array
  states: jax.Array
  actions: jax.Array
  rewards: jax.Array
  masks: jax.Array
  next_rows: jax.Array
  task_ids: jax.Array


def to_device(dataset: InMemoryDataset, device: jax.Device | None = None) -> DeviceTransitions:
  """Copy the dataset's arrays to `device` (default: the first accelerator) once."""
  arrays = DeviceTransitions(
      images=dataset.images, states=dataset.states, actions=dataset.actions,
      rewards=dataset.rewards, masks=dataset.masks,
      next_rows=dataset.next_rows.astype("int32"), task_ids=dataset.task_ids)
  return jax.device_put(arrays, device)


def sample_device_batch(data: DeviceTransitions, key: jax.Array, count: int,
                        num_tasks: int) -> Batch:
  """`count` transitions uniformly with replacement; count and num_tasks must be static."""
  rows = jax.random.randint(key, (count,), 0, data.rewards.shape[0])
  next_rows = data.next_rows[rows]
  return Batch(images=data.images[rows], states=data.states[rows], actions=data.actions[rows],
               rewards=data.rewards[rows], masks=data.masks[rows],
               next_images=data.images[next_rows], next_states=data.states[next_rows],
               tasks=jax.nn.one_hot(data.task_ids[rows], num_tasks, dtype=jnp.float32))


def sample_mixed_batch(prior: DeviceTransitions | None, target: DeviceTransitions | None,
                       key: jax.Array, batch_size: int, prior_count: int,
                       num_tasks: int) -> Batch:
  """prior_count prior rows then batch_size - prior_count target rows (as `BatchMixer`).

  prior_count comes from `MixingSchedule.prior_count(step, batch_size)` on the host; it takes
  two values over a run (B, then floor(B * tau)), so a jitted caller compiles at most twice.
  """
  if not 0 <= prior_count <= batch_size:
    raise ValueError(f"sample_mixed_batch: prior_count must be in [0, {batch_size}], "
                     f"got {prior_count}")
  prior_key, target_key = jax.random.split(key)
  parts = []
  for name, data, part_key, count in (("prior", prior, prior_key, prior_count),
                                      ("target", target, target_key, batch_size - prior_count)):
    if count == 0:
      continue
    if data is None:
      raise ValueError(f"sample_mixed_batch: {count} {name} rows requested but no {name} data")
    parts.append(sample_device_batch(data, part_key, count, num_tasks))
  return Batch(*(jnp.concatenate(fields) for fields in zip(*parts)))
