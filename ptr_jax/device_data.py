"""InMemoryDataset arrays on the accelerator, and rows gathered from them inside jit (`gather`):
the training loop's device-resident rows (`ptr_jax.dispatch`), and a prior split over the devices
of a mesh, sampled where it lives (`shard_transitions`, `sample_sharded_batch`,
`jit_sampled_update`), for prior sets too large for one card.

Lives outside `ptr_jax.data` because it needs jax. The arrays are the in-memory dataset's, so
labels, s' indices and one-hot ids are exactly those of the numpy path; the sharded sampler's
random rows differ (jax.random instead of numpy). Memory: one frame per step (128x128x3 uint8 =
48 KiB), e.g. 100k bridge steps at 128x128 take 4.9 GB; split over D devices each holds about
1/D of the prior frames.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from ptr_jax.data.memory import InMemoryDataset
from ptr_jax.host_shares import episode_lengths, split_balanced
from ptr_jax.parallel import DATA_AXIS, PyTree, batch_sharding, replicated, state_shardings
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


def _host_arrays(dataset: InMemoryDataset) -> DeviceTransitions:
  """The dataset's arrays in DeviceTransitions form, still numpy on the host."""
  return DeviceTransitions(
      images=dataset.images, states=dataset.states, actions=dataset.actions,
      rewards=dataset.rewards, masks=dataset.masks,
      next_rows=dataset.next_rows.astype(np.int32), task_ids=dataset.task_ids)


def gather(data: DeviceTransitions, rows: jax.Array, num_tasks: int) -> Batch:
  """The transitions at `rows` of `data` (each with its s' row), one-hot tasks of `num_tasks`."""
  next_rows = data.next_rows[rows]
  return Batch(images=data.images[rows], states=data.states[rows], actions=data.actions[rows],
               rewards=data.rewards[rows], masks=data.masks[rows],
               next_images=data.images[next_rows], next_states=data.states[next_rows],
               tasks=jax.nn.one_hot(data.task_ids[rows], num_tasks, dtype=jnp.float32))


class ShardedTransitions(NamedTuple):
  """Device-resident data for sampling inside jit on a mesh of D devices.

  prior: DeviceTransitions whose fields are (D * R, ...) arrays with rows split over "data":
    device d holds rows d*R:(d+1)*R, whole episodes first, then zero padding that is never drawn;
    next_rows index the device's own R rows (an episode never straddles devices). None without
    prior data. Each card holds ~1/D of the frames, so a prior set too large for one card fits on
    several.
  prior_rows: (D,) int32 split over "data": the number of real rows of each device's part.
  target: DeviceTransitions replicated on every device (the few target demonstrations), or None.
  """

  prior: DeviceTransitions | None
  prior_rows: jax.Array | None
  target: DeviceTransitions | None


def _padded(arrays: DeviceTransitions, rows: int) -> DeviceTransitions:
  return DeviceTransitions(*(np.concatenate(
      [field, np.zeros((rows - field.shape[0],) + field.shape[1:], field.dtype)])
      for field in arrays))


def shard_transitions(prior: InMemoryDataset | None, target: InMemoryDataset | None,
                      mesh: Mesh) -> ShardedTransitions:
  """Splits `prior` by whole episode over this host's devices of `mesh` (balanced by steps) and
  replicates `target` on every device.

  One host: prior is the whole prior set. Several hosts: prior is this host's share
  (`host_shares.process_share`, or loaded from `host_shares.host_share` records); the
  per-device row count R is agreed across hosts. target must be the same on every host. Each
  device's part is copied to its device on its own, so the host never holds a second padded copy
  of the whole set.
  """
  local_devices = mesh.local_devices
  if prior is None:
    sharded, prior_rows = None, None
  else:
    groups = split_balanced(episode_lengths(prior), len(local_devices))
    parts = [_host_arrays(prior.episodes_subset(group)) for group in groups]
    counts = [part.rewards.shape[0] for part in parts]
    rows = max(counts)
    if jax.process_count() > 1:
      from jax.experimental import multihost_utils
      rows = int(np.max(multihost_utils.process_allgather(np.int64(rows))))
    sharding = batch_sharding(mesh)

    def assemble(blocks: list[np.ndarray]) -> jax.Array:
      shape = (mesh.size * blocks[0].shape[0],) + blocks[0].shape[1:]
      return jax.make_array_from_single_device_arrays(
          shape, sharding, [jax.device_put(block, device)
                            for block, device in zip(blocks, local_devices)])

    padded = [_padded(part, rows) for part in parts]
    sharded = DeviceTransitions(*(assemble(list(blocks)) for blocks in zip(*padded)))
    prior_rows = assemble([np.asarray([count], np.int32) for count in counts])
  replicated_target = (None if target is None
                       else jax.device_put(_host_arrays(target), replicated(mesh)))
  return ShardedTransitions(sharded, prior_rows, replicated_target)


def sample_sharded_batch(data: ShardedTransitions, key: jax.Array, mesh: Mesh, *, batch_size: int,
                         prior_count: int, num_tasks: int) -> Batch:
  """A global batch of `batch_size` rows split over "data", drawn where the data lives.

  Exactly `prior_count` prior rows in the global batch (from MixingSchedule.prior_count on the
  global batch size): device d draws share_of(prior_count, d, D) rows uniformly from its own
  episodes, then the rest of its batch_size / D rows uniformly from the replicated target set.
  No frame crosses devices. Each device's rows are uniform over its part; the parts are balanced
  by steps, so a prior row's chance differs between devices by at most about one episode's length
  over the part's length. Sizes are static: call inside jit, with `data` an argument of the jitted
  function (closed over, the arrays would be baked into the executable); `jit_sampled_update`
  does both.
  """
  num_devices = mesh.size
  if batch_size % num_devices:
    raise ValueError(f"sample_sharded_batch: batch_size {batch_size} is not divisible by "
                     f"{num_devices} devices")
  if not 0 <= prior_count <= batch_size:
    raise ValueError(f"sample_sharded_batch: prior_count must be in [0, {batch_size}], "
                     f"got {prior_count}")
  local_batch = batch_size // num_devices
  # Static bounds on any device's prior and target rows; the per-device counts differ by <= 1.
  max_prior = min(-(-prior_count // num_devices), local_batch)
  max_target = local_batch - prior_count // num_devices
  for name, part, count in (("prior", data.prior, max_prior), ("target", data.target, max_target)):
    if count and part is None:
      raise ValueError(f"sample_sharded_batch: {name} rows requested but no {name} data")

  def local(prior, prior_rows, target, key):
    device = jax.lax.axis_index(DATA_AXIS)
    local_prior = prior_count // num_devices + (device < prior_count % num_devices)
    prior_key, target_key = jax.random.split(jax.random.fold_in(key, device))
    slots = jnp.arange(local_batch)
    # Slot j of this device takes prior row j while j < local_prior, else target row
    # j - local_prior; only max_prior + max_target <= local_batch + 1 rows are gathered.
    if not max_target:
      return gather(prior, jax.random.randint(prior_key, (local_batch,), 0, prior_rows[0]),
                     num_tasks)
    target_part = gather(target, jax.random.randint(target_key, (max_target,), 0,
                                                     target.rewards.shape[0]), num_tasks)
    target_part = jax.tree.map(
        lambda field: field[jnp.clip(slots - local_prior, 0, max_target - 1)], target_part)
    if not max_prior:
      return target_part
    prior_part = gather(prior, jax.random.randint(prior_key, (max_prior,), 0, prior_rows[0]),
                         num_tasks)
    is_prior = slots < local_prior
    return jax.tree.map(
        lambda p, t: jnp.where(is_prior.reshape((-1,) + (1,) * (t.ndim - 1)),
                               p[jnp.minimum(slots, max_prior - 1)], t), prior_part, target_part)

  spec = PartitionSpec(DATA_AXIS)
  return jax.shard_map(local, mesh=mesh, in_specs=(spec, spec, PartitionSpec(), PartitionSpec()),
                       out_specs=spec)(data.prior, data.prior_rows, data.target, key)


def jit_sampled_update(update_fn: Callable[[PyTree, Batch], tuple[PyTree, dict]], mesh: Mesh,
                       state: PyTree, *, batch_size: int, num_tasks: int, donate: bool = True):
  """A jitted step that draws its global batch where the data lives, then updates: no host work.

  Returns step(state, data, key, prior_count) -> (state, metrics), with data a
  `ShardedTransitions`, key the data key of this step (e.g. jax.random.fold_in(data_key, step),
  so a resumed run draws the same batches) and prior_count static: from
  MixingSchedule.prior_count(step, batch_size); it takes two values over a run, so the step
  compiles at most twice. State and metrics shardings as in `jit_update`.
  """
  shardings = state_shardings(state, mesh)

  def sampled_update(state, data, key, prior_count):
    batch = sample_sharded_batch(data, key, mesh, batch_size=batch_size, prior_count=prior_count,
                                 num_tasks=num_tasks)
    return update_fn(state, batch)

  return jax.jit(sampled_update, static_argnames="prior_count",
                 out_shardings=(shardings, replicated(mesh)),
                 donate_argnums=0 if donate else ())
