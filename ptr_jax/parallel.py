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
(`ptr_jax.host_shares`) and `shard_batch` assembles the global batch from the hosts' shares. A
prior dataset too large for one card can instead live split over the devices
(`device_data.shard_transitions`).

Why the state is replicated and not sharded: the whole state of the largest PTR learner (ResNet-50
at 128x128: 84M parameters, target critics and Adam moments) is 1.1 GiB (ResNet-34: 0.97 GiB),
small next to an 80 GB card and to the step's activations, so sharding parameters or optimiser
moments (ZeRO/FSDP) would save little memory and add all-gathers to every step.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

from ptr_jax.types import Batch

DATA_AXIS = "data"
PyTree = Any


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
