"""Data-parallel training over devices and hosts with JAX's own machinery (issue 6).

One 1-D device mesh with a single axis, "data": every batch is split along its leading (row) axis
over the devices, the agent state is replicated, and the update is the very same pure function,
jitted with those shardings; XLA (GSPMD) inserts the all-reduces of the gradients and of every
batch statistic (loss means, BatchNorm moments), so the step computes exactly what one device
computes on the same global batch.

    mesh = parallel.make_mesh()                                  # all devices
    state = parallel.put_state(cql.create(config, key, batch), mesh)
    step = parallel.jit_update(functools.partial(cql.update, config=config), mesh, state)
    state, metrics = step(state, parallel.shard_batch(batch, mesh))

Randomness: `update` splits the replicated `state.rng` and draws every per-example value (crop
offsets, colour jitter, sampled actions) for the whole global batch inside jit. With
`jax_threefry_partitionable` (on by default) the bits do not depend on the sharding, so 4 devices
draw what 1 device draws, row for row, and no two shards repeat a draw. Keys must never be split
per device by hand.

Several hosts: call `initialize_distributed(config.mesh)` before any other jax call; every host runs
the same program; the mesh spans all global devices; each host reads only its share of the data
(`host_share`, `process_share`, `host_mixer`) and `shard_batch` assembles the global batch from the
hosts' shares; a checkpoint keeps every host's sampler positions (`checkpoint_data_state`,
`host_data_state`), so a run resumed on as many hosts draws what the interrupted one would have. The
device-resident path (`shard_transitions`, `sample_sharded_batch`) splits a prior dataset over the
devices so that data too large for one card fits on several.

Why the state is replicated and not sharded: the whole state of the largest PTR learner (ResNet-50
at 128x128: 84M parameters, target critics and Adam moments) is 1.1 GiB (ResNet-34: 0.97 GiB),
small next to an 80 GB card and to the step's activations, so sharding parameters or optimiser
moments (ZeRO/FSDP) would save little memory and add all-gathers to every step.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from typing import Any, Callable, NamedTuple, Sequence, TypeVar

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

from ptr_jax.data.memory import InMemoryDataset
from ptr_jax.data.mixing import BatchMixer, MixingSchedule, TransitionSampler
from ptr_jax.data.vocab import TaskVocabulary
from ptr_jax.device_data import DeviceTransitions
from ptr_jax.types import Batch

DATA_AXIS = "data"
PyTree = Any
Item = TypeVar("Item")


# ---------------------------------------------------------------------------------------------
# Processes and the mesh.


def initialize_distributed(mesh_config) -> bool:
  """Starts multi-host JAX (`jax.distributed.initialize`) when `mesh_config.multi_host` is set.

  Call it first thing in a launcher, before any other jax call. mesh_config (config.mesh) fields:
    multi_host: bool; False (the default) does nothing and returns False.
    coordinator_address: "host:port" of process 0; "" = detect from the cluster (SLURM, Open MPI,
      Kubernetes/GKE, Cloud TPU), as jax.distributed.initialize does with no arguments.
    num_processes: 0 = detect.  process_id: -1 = detect.
  Returns True when multi-host JAX is running (also when it was already initialised).
  """
  if not mesh_config.get("multi_host", False):
    return False
  if jax.distributed.is_initialized():
    return True
  num_processes = mesh_config.get("num_processes", 0)
  process_id = mesh_config.get("process_id", -1)
  jax.distributed.initialize(
      coordinator_address=mesh_config.get("coordinator_address", "") or None,
      num_processes=num_processes if num_processes > 0 else None,
      process_id=process_id if process_id >= 0 else None)
  return True


def make_mesh(num_devices: int | None = None) -> Mesh:
  """A 1-D mesh with axis "data" over the first `num_devices` devices (None or 0: all of them).

  On several hosts the mesh spans every global device (jax.devices() lists them all); a subset
  would leave some hosts without a device and is refused.
  """
  devices = jax.devices()
  num_devices = num_devices or len(devices)
  if not 1 <= num_devices <= len(devices):
    raise ValueError(f"make_mesh: num_devices={num_devices} but {len(devices)} device(s) are "
                     f"visible ({devices[0].platform})")
  if jax.process_count() > 1 and num_devices != len(devices):
    raise ValueError(f"make_mesh: with {jax.process_count()} processes the mesh must span all "
                     f"{len(devices)} devices, got num_devices={num_devices}")
  # Auto axes: shardings propagate through the update as GSPMD decides. jax.make_mesh defaults to
  # Explicit axes, which would make every jnp op in the agents sharding-typed.
  return jax.make_mesh((num_devices,), (DATA_AXIS,), axis_types=(AxisType.Auto,),
                       devices=devices[:num_devices])


def mesh_from_config(mesh_config) -> Mesh | None:
  """config.mesh -> a mesh, or None for the plain single-device path (the default).

  None when mesh_config is None, or num_devices == 1 on one host; num_devices 0 = all devices.
  """
  if mesh_config is None:
    return None
  num_devices = mesh_config.get("num_devices", 1)
  if num_devices == 1 and jax.process_count() == 1:
    return None
  return make_mesh(num_devices)


# ---------------------------------------------------------------------------------------------
# Shardings, placement and the jitted step.


def batch_sharding(mesh: Mesh) -> NamedSharding:
  """Rows (leading axis) split over "data", every other axis whole."""
  return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
  """A full copy on every device."""
  return NamedSharding(mesh, PartitionSpec())


def state_shardings(state: PyTree, mesh: Mesh) -> PyTree:
  """One sharding per state leaf, all replicated (see the module docstring for why).

  Also the `shardings` argument of `checkpoints.restore`, so that a checkpoint written under any
  device count is restored onto this mesh.
  """
  sharding = replicated(mesh)
  return jax.tree.map(lambda _: sharding, state)


def put_state(state: PyTree, mesh: Mesh) -> PyTree:
  """A copy of the state replicated on every device of the mesh.

  Always a copy (never aliasing `state`'s buffers), so donating it to the step leaves `state`
  usable. On several hosts every host must hold the same state (same config and seed); jax
  checks it.
  """
  shardings = state_shardings(state, mesh)
  if jax.process_count() == 1:
    # device_put reuses the source device's buffer for that device's copy (even with
    # may_alias=False in jax 0.11), and a donating step would then delete `state`: copy first.
    return jax.device_put(jax.tree.map(jnp.copy, state), shardings)
  return jax.tree.map(_put_from_host, state, shardings)


def _put_from_host(leaf: jax.Array, sharding: NamedSharding) -> jax.Array:
  # A leaf committed to one local device cannot be device_put onto other hosts' devices; its host
  # copy can (jax asserts it is equal on every process). Typed keys travel as their key data.
  if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
    data = jax.device_put(np.asarray(jax.random.key_data(leaf)), sharding)
    return jax.random.wrap_key_data(data, impl=jax.random.key_impl(leaf))
  return jax.device_put(np.asarray(leaf), sharding)


def _check_rows(batch: PyTree, divisor: int, what: str) -> None:
  rows = {leaf.shape[0] for leaf in jax.tree.leaves(batch)}
  if len(rows) != 1:
    raise ValueError(f"shard_batch: the {what} fields have different row counts {sorted(rows)}")
  (count,) = rows
  if count % divisor:
    raise ValueError(f"shard_batch: the {what} has {count} rows, not divisible by {divisor} "
                     "devices; choose a batch size that is a multiple of the device count")


def shard_batch(batch: Batch, mesh: Mesh) -> Batch:
  """The global batch as arrays whose rows are split over "data".

  One host: `batch` is the global batch (B rows, B a multiple of the mesh size; numpy or jax
  arrays). Several hosts: `batch` is this host's share, B / process_count rows with the same
  shapes on every host; the global (B, ...) arrays are assembled from the shares
  (jax.make_array_from_process_local_data), so no host ever holds other hosts' rows. Host shares
  are stacked in process order.
  """
  sharding = batch_sharding(mesh)
  if jax.process_count() == 1:
    _check_rows(batch, mesh.size, "batch")
    return jax.device_put(batch, sharding)
  _check_rows(batch, len(mesh.local_devices), "host's share of the batch")
  return jax.tree.map(
      lambda leaf: jax.make_array_from_process_local_data(sharding, np.asarray(leaf)), batch)


def jit_update(update_fn: Callable[[PyTree, Batch], tuple[PyTree, dict]], mesh: Mesh,
               state: PyTree, *, donate: bool = True):
  """`update_fn(state, batch) -> (state, metrics)` jitted for data parallelism on `mesh`.

  in_shardings: the state replicated (as `state_shardings(state, mesh)`), every batch field split
  by rows; out_shardings: the same state shardings (so the next call hits the same executable)
  and replicated metrics. donate: reuse the input state's buffers for the output state (the
  caller must not read the old state afterwards). The global batch size must be a multiple of
  the mesh size.
  """
  shardings = state_shardings(state, mesh)
  return jax.jit(update_fn, in_shardings=(shardings, batch_sharding(mesh)),
                 out_shardings=(shardings, replicated(mesh)),
                 donate_argnums=0 if donate else ())


# ---------------------------------------------------------------------------------------------
# Each host reads only its share of the data.


def split_balanced(lengths: Sequence[int], parts: int) -> list[list[int]]:
  """Positions 0..len(lengths)-1 in `parts` groups of nearly equal total length.

  Longest first onto the lightest group (ties: the lower group); every group is sorted and
  non-empty, and the result is deterministic, so every host computes the same split.
  """
  if parts < 1:
    raise ValueError(f"split_balanced: parts must be >= 1, got {parts}")
  if len(lengths) < parts:
    raise ValueError(f"split_balanced: {len(lengths)} item(s) cannot fill {parts} parts; every "
                     "host and device needs at least one whole episode")
  groups, totals = [[] for _ in range(parts)], [0] * parts
  for position in sorted(range(len(lengths)), key=lambda p: (-lengths[p], p)):
    lightest = min(range(parts), key=lambda g: (totals[g], g))
    groups[lightest].append(position)
    totals[lightest] += lengths[position]
  return [sorted(group) for group in groups]


def _process(process_index: int | None, process_count: int | None) -> tuple[int, int]:
  index = jax.process_index() if process_index is None else process_index
  count = jax.process_count() if process_count is None else process_count
  if not 0 <= index < count:
    raise ValueError(f"process_index {index} is not in [0, {count})")
  return index, count


def host_share(items: Sequence[Item], lengths: Sequence[int], *, process_index: int | None = None,
               process_count: int | None = None) -> list[Item]:
  """This host's items (e.g. RLDS `EpisodeRecord`s before any frame is decoded, with lengths
  [record.length ...]), balanced by length over hosts; defaults: this process of all processes.

  Feed the share to `RldsTransitionSource(index, records, ...)` or
  `InMemoryDataset.from_episodes`, so that each host reads and decodes only its own episodes.
  """
  if len(items) != len(lengths):
    raise ValueError(f"host_share: {len(items)} items but {len(lengths)} lengths")
  index, count = _process(process_index, process_count)
  return [items[p] for p in split_balanced(lengths, count)[index]]


def _episode_lengths(dataset: InMemoryDataset) -> list[int]:
  return np.diff(dataset.episode_starts).tolist()


def process_share(dataset: InMemoryDataset, *, process_index: int | None = None,
                  process_count: int | None = None) -> InMemoryDataset:
  """This host's whole episodes of an InMemoryDataset (s' never crosses hosts), balanced by steps.

  For data every host can read cheaply; to avoid reading the others' episodes at all, split the
  episode records with `host_share` before loading.
  """
  index, count = _process(process_index, process_count)
  return dataset.episodes_subset(split_balanced(_episode_lengths(dataset), count)[index])


def share_of(total: int, index: int, count: int) -> int:
  """Part `index` of `total` split into `count` near-equal integers (the first total % count get
  one more); the parts sum to `total` exactly."""
  return total // count + (1 if index < total % count else 0)


@dataclasses.dataclass(frozen=True)
class HostShareSchedule:
  """A MixingSchedule seen from one host: the host's part of floor(B * tau) for the GLOBAL batch.

  Per-host floor(B/P * tau) would lose rows (B=64, P=4, tau=0.9: 4 * 14 = 56 instead of 57); here
  the hosts' prior counts add up to exactly schedule.prior_count(step, global_batch_size).
  """

  schedule: MixingSchedule
  global_batch_size: int
  process_index: int
  process_count: int

  def __post_init__(self):
    if self.global_batch_size % self.process_count:
      raise ValueError(f"HostShareSchedule: global batch {self.global_batch_size} is not divisible "
                       f"by {self.process_count} processes")

  @property
  def local_batch_size(self) -> int:
    return self.global_batch_size // self.process_count

  def tau_at(self, step: int) -> float:
    return self.schedule.tau_at(step)

  def prior_count(self, step: int, batch_size: int) -> int:
    if batch_size != self.local_batch_size:
      raise ValueError(f"HostShareSchedule: asked for a batch of {batch_size}, but this host's "
                       f"share is {self.local_batch_size} rows")
    total = self.schedule.prior_count(step, self.global_batch_size)
    return share_of(total, self.process_index, self.process_count)


def host_mixer(prior: TransitionSampler | None, target: TransitionSampler | None,
               schedule: MixingSchedule, global_batch_size: int, vocab: TaskVocabulary, *,
               process_index: int | None = None, process_count: int | None = None) -> BatchMixer:
  """A BatchMixer for this host's share (global_batch_size / process_count rows) of each batch.

  prior / target sample from this host's data (`process_share`; seed each host differently when
  hosts share data). Over all hosts each global batch holds exactly floor(B * tau) prior rows
  (`HostShareSchedule`); its data/... metrics describe this host's share.
  """
  index, count = _process(process_index, process_count)
  share = HostShareSchedule(schedule, global_batch_size, index, count)
  return BatchMixer(prior, target, share, share.local_batch_size, vocab)


# ---------------------------------------------------------------------------------------------
# The hosts' data-stream positions in a checkpoint.


def checkpoint_data_state(state: dict) -> dict:
  """What a checkpoint stores of the data streams: this host's `state` (`BatchMixer.get_state()`)
  on one host; on several, {"hosts": [every host's state, in process order]}, gathered by a
  collective, so every host must call it at the same save (the train loop does) and the one
  checkpoint holds every host's sampler positions."""
  if jax.process_count() == 1:
    return state
  from jax.experimental import multihost_utils  # pylint: disable=import-outside-toplevel
  encoded = np.frombuffer(json.dumps(state).encode(), np.uint8)
  length = int(np.max(multihost_utils.process_allgather(np.int64(encoded.size))))
  rows = multihost_utils.process_allgather(np.pad(encoded, (0, length - encoded.size)))
  return {"hosts": [json.loads(bytes(row).rstrip(b"\0")) for row in np.asarray(rows)]}


def host_data_state(saved: dict, *, process_index: int | None = None,
                    process_count: int | None = None) -> dict | None:
  """This host's part of a `checkpoint_data_state` record, or None (logged) when the checkpoint
  was written by another number of hosts: the hosts' episode shares differ then, so each host's
  data stream starts afresh. Defaults: this process of all processes."""
  index, count = _process(process_index, process_count)
  hosts = saved["hosts"] if "hosts" in saved else [saved]
  if len(hosts) != count:
    logging.warning("the checkpoint's data streams were written by %d host(s), this run has %d: "
                    "each host's data stream restarts (the state resumes exactly)", len(hosts),
                    count)
    return None
  return hosts[index]


# ---------------------------------------------------------------------------------------------
# A device-resident prior dataset split over the devices.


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


def _device_arrays(dataset: InMemoryDataset) -> DeviceTransitions:
  return DeviceTransitions(
      images=dataset.images, states=dataset.states, actions=dataset.actions,
      rewards=dataset.rewards, masks=dataset.masks,
      next_rows=dataset.next_rows.astype(np.int32), task_ids=dataset.task_ids)


def _padded(arrays: DeviceTransitions, rows: int) -> DeviceTransitions:
  return DeviceTransitions(*(np.concatenate(
      [field, np.zeros((rows - field.shape[0],) + field.shape[1:], field.dtype)])
      for field in arrays))


def shard_transitions(prior: InMemoryDataset | None, target: InMemoryDataset | None,
                      mesh: Mesh) -> ShardedTransitions:
  """Splits `prior` by whole episode over this host's devices of `mesh` (balanced by steps) and
  replicates `target` on every device.

  One host: prior is the whole prior set. Several hosts: prior is this host's share
  (`process_share`, or loaded from `host_share` records); the per-device row count R is agreed
  across hosts. target must be the same on every host. Each device's part is copied to its
  device on its own, so the host never holds a second padded copy of the whole set.
  """
  local_devices = mesh.local_devices
  if prior is None:
    sharded, prior_rows = None, None
  else:
    groups = split_balanced(_episode_lengths(prior), len(local_devices))
    parts = [_device_arrays(prior.episodes_subset(group)) for group in groups]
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
                       else jax.device_put(_device_arrays(target), replicated(mesh)))
  return ShardedTransitions(sharded, prior_rows, replicated_target)


def _gather(data: DeviceTransitions, rows: jax.Array, num_tasks: int) -> Batch:
  """The transitions at `rows` of one device's arrays (as device_data.sample_device_batch)."""
  next_rows = data.next_rows[rows]
  return Batch(images=data.images[rows], states=data.states[rows], actions=data.actions[rows],
               rewards=data.rewards[rows], masks=data.masks[rows],
               next_images=data.images[next_rows], next_states=data.states[next_rows],
               tasks=jax.nn.one_hot(data.task_ids[rows], num_tasks, dtype=jnp.float32))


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
      return _gather(prior, jax.random.randint(prior_key, (local_batch,), 0, prior_rows[0]),
                     num_tasks)
    target_part = _gather(target, jax.random.randint(target_key, (max_target,), 0,
                                                     target.rewards.shape[0]), num_tasks)
    target_part = jax.tree.map(
        lambda field: field[jnp.clip(slots - local_prior, 0, max_target - 1)], target_part)
    if not max_prior:
      return target_part
    prior_part = _gather(prior, jax.random.randint(prior_key, (max_prior,), 0, prior_rows[0]),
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
