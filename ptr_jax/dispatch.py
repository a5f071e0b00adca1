"""Several updates per dispatch, and where their batches are gathered.

The training loop asks for the updates that take the state from step `start` to step `stop` at
once (`<phase>.updates_per_dispatch` of them between log and checkpoint steps): one jitted
`lax.scan` over the update (written out update by update on CPU; K = 1 is the update alone), so
the host returns to Python once per K updates instead of once per update. Every batch is still
drawn by the run's `BatchMixer`, with the same generators, schedule and exact floor(B * tau)
prior rows, and resumes from the same sampler state; what differs is where its rows are gathered
(`data.placement`):

  "device"  in-memory data (the simulated experiments) live on the accelerator, copied there
            once (`build_device_rows`); the host draws only row indices, (K, B) int32 per
            dispatch, and the frames are gathered inside the scan. The default for in-memory
            data.
  "host"    the host gathers each batch (the streamed bridge prior, whose rows tf.data yields,
            or data that does not fit the accelerator) and copies K stacked batches per
            dispatch.

Both give the same batches, hence (on CPU, fixed seed) the same parameters, whatever K is
(tested). Metrics come back as device arrays of the dispatch's last update; the loop copies them
to the host on log steps only.
"""

from __future__ import annotations

import functools
from typing import Callable, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ptr_jax import parallel
from ptr_jax.agents import get_agent
from ptr_jax.agents.common import stack_trees
from ptr_jax.data.memory import InMemoryDataset, InMemorySampler
from ptr_jax.data.mixing import BatchMixer
from ptr_jax.device_data import DeviceTransitions, gather
from ptr_jax.types import Batch

PLACEMENTS = ("device", "host")
# Device-resident data may take at most this share of the accelerator's memory: the update's
# activations, the state and XLA's workspace need the rest.
MAX_DEVICE_DATA_FRACTION = 0.6


def _bucket(rows: int) -> int:
  return 1 << max(0, int(rows - 1).bit_length())


def device_bytes(datasets: Sequence[InMemoryDataset | None]) -> int:
  """Bytes that `build_device_rows` puts on each device for these datasets, padding included."""
  present = [dataset for dataset in datasets if dataset is not None]
  rows = _bucket(sum(dataset.num_transitions for dataset in present))
  per_row = sum(array.itemsize * int(np.prod(array.shape[1:]))
                for array in (present[0].images, present[0].states, present[0].actions))
  return rows * (per_row + 4 * 4)  # + rewards, masks, next_rows, task_ids


def build_device_rows(prior: InMemoryDataset | None, target: InMemoryDataset | None,
                      mesh: Mesh | None) -> tuple[DeviceTransitions, dict[str, int]]:
  """(rows, offsets): the prior and target datasets as one row-indexed set of device arrays,
  prior rows first, offsets {"prior": 0, "target": prior rows}, next_rows in the joint
  numbering. The row count is padded to a power of two (zeros, never indexed), so the runs of one
  process whose data differ a little in size (a pre-training and a fine-tuning phase, a held-out
  split) share one compiled dispatch. Copied once to the first local device, or replicated on
  every device of `mesh` (each device gathers its own rows of the global batch)."""
  parts, offsets, start = [], {}, 0
  for name, dataset in (("prior", prior), ("target", target)):
    if dataset is None:
      continue
    offsets[name] = start
    parts.append((dataset, start))
    start += dataset.num_transitions
  padded = _bucket(start)

  def joint(field: str, dtype=None) -> np.ndarray:
    arrays = [getattr(dataset, field) for dataset, _ in parts]
    if field == "next_rows":
      arrays = [dataset.next_rows + offset for dataset, offset in parts]
    array = np.concatenate(arrays).astype(dtype or arrays[0].dtype, copy=False)
    return np.concatenate([array, np.zeros((padded - start,) + array.shape[1:], array.dtype)])

  rows = DeviceTransitions(
      images=joint("images"), states=joint("states"), actions=joint("actions"),
      rewards=joint("rewards"), masks=joint("masks"), next_rows=joint("next_rows", np.int32),
      task_ids=joint("task_ids", np.int32))
  where = jax.local_devices()[0] if mesh is None else parallel.replicated(mesh)
  return jax.device_put(rows, where), offsets


def choose_placement(data_config, mixers: Sequence[BatchMixer],
                     fingerprints: Sequence[Mapping[str, str]], mesh: Mesh | None) -> str:
  """Where the runs' rows are gathered: data_config.placement, by default "device" for in-memory
  data on one host and "host" otherwise (a streamed prior has no other place). An explicit
  "device" that cannot work is refused (`check_placement`), never replaced by "host"; the runs
  (seeds) must share their data, which the device holds once."""
  placement = (data_config or {}).get("placement") or None
  if placement is None:
    in_memory = all(isinstance(source, InMemorySampler) for mixer in mixers
                    for source in (mixer.prior, mixer.target) if source is not None)
    placement = "device" if in_memory and jax.process_count() == 1 else "host"
  check_placement(placement, mixers, mesh)
  if placement == "device" and len({tuple(sorted(f.items())) for f in fingerprints}) > 1:
    raise ValueError("data.placement='device' shares one copy of the data between the seeds, but "
                     f"their datasets differ (fingerprints {[dict(f) for f in fingerprints]})")
  return placement


def check_placement(placement: str, mixers: Sequence[BatchMixer], mesh: Mesh | None) -> None:
  """Refuses a device placement that cannot work, before any training: unknown names, samplers
  that do not hold their data in memory (the streamed prior), several hosts, and data larger
  than MAX_DEVICE_DATA_FRACTION of the accelerator's memory (where the backend reports it)."""
  if placement not in PLACEMENTS:
    raise ValueError(f"data.placement must be one of {PLACEMENTS}, got {placement!r}")
  if placement == "host":
    return
  sources = [source for mixer in mixers for source in (mixer.prior, mixer.target)
             if source is not None]
  streamed = sorted({type(source).__name__ for source in sources
                     if not isinstance(source, InMemorySampler)})
  if streamed:
    raise ValueError(f"data.placement='device' needs in-memory data, but the run samples from "
                     f"{', '.join(streamed)} (a streamed prior: data.stream_prior); set "
                     "--config.data.placement=host")
  if jax.process_count() > 1:
    raise ValueError("data.placement='device' runs on one host (each host holds a different "
                     "share of the data); set --config.data.placement=host for multi-host runs")
  mixer = mixers[0]
  datasets = [None if source is None else source.dataset for source in (mixer.prior, mixer.target)]
  needed = device_bytes(datasets)
  limit = device_memory_limit()
  if limit and needed > MAX_DEVICE_DATA_FRACTION * limit:
    raise ValueError(f"data.placement='device': the prior and target data take "
                     f"{needed / 2**30:.1f} GiB per device, more than "
                     f"{MAX_DEVICE_DATA_FRACTION:.0%} of the {limit / 2**30:.1f} GiB of "
                     f"{jax.local_devices()[0].device_kind}; set --config.data.placement=host "
                     "(batches gathered on the host) or use smaller images")


def device_memory_limit() -> int | None:
  """Bytes the first local device may allocate, where the backend says (GPUs); None on CPU."""
  return (jax.local_devices()[0].memory_stats() or {}).get("bytes_limit")


def _track_nonfinite(first_bad_step: dict, metrics: dict, step: jax.Array) -> dict:
  """metric name -> the first step at which it was non-finite (-1: never). step and the metrics
  may carry a leading seed axis (seed-vmapped runs share one step counter)."""
  step = jnp.max(step)
  return {name: jnp.where((first_bad < 0) & ~jnp.all(jnp.isfinite(metrics[name])), step,
                          first_bad)
          for name, first_bad in first_bad_step.items()}


SEED_BATCHINGS = ("vmap", "unroll")


def over_seeds(update: Callable, num_seeds: int, seed_batching: str = "vmap") -> Callable:
  """update(state, batch) -> (state, metrics) applied to states and batches with a leading seed
  axis of num_seeds. "vmap" batches the seeds into every operation, so a convolution with each
  seed's own kernel becomes one grouped convolution (feature_group_count = num_seeds); "unroll"
  writes the update out once per seed inside the same jit (dense convolutions, num_seeds times
  the ops) and stacks the results. The two compute the same update, to float rounding."""
  if seed_batching == "vmap":
    return jax.vmap(update)
  if seed_batching != "unroll":
    raise ValueError(f"seed_batching must be one of {SEED_BATCHINGS}, got {seed_batching!r}")

  def unrolled(state, batch):
    outputs = [update(*jax.tree.map(lambda leaf, i=i: leaf[i], (state, batch)))
               for i in range(num_seeds)]
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *outputs)
  return unrolled


_DISPATCHES: dict[tuple, Callable] = {}


def compiled_dispatch(agent_config, *, placement: str, num_tasks: int, num_seeds: int = 0,
                      mesh: Mesh | None = None, state=None,
                      seed_batching: str = "vmap") -> Callable:
  """jit(scan of the update) for one agent config, built once per process and setting:

    dispatch(state, first_bad_step, data, rows_or_batches) -> (state, first_bad_step, metrics)

  placement "device": data is `build_device_rows`'s and rows_or_batches a (K, [S,] B) int32 array;
  "host": data is None and rows_or_batches a Batch of (K, [S,] B, ...) arrays. K is the leading
  axis (compiled once per K). num_seeds > 0: the state, rows and batches carry a seed axis and
  the update runs over it as seed_batching says (`over_seeds`; one device). mesh: the state
  replicated (`state` gives its structure) and the rows split over "data". The state and the
  non-finite record are donated; metrics are those of the last update.
  """
  key = (agent_config.to_json_best_effort(sort_keys=True), placement, num_tasks, num_seeds, mesh,
         seed_batching)
  if key in _DISPATCHES:
    return _DISPATCHES[key]
  update = functools.partial(get_agent(agent_config.kind).update, config=agent_config)
  if num_seeds:
    if mesh is not None:
      raise ValueError("compiled_dispatch: seed-vmapped updates run on one device (mesh=None)")
    update = over_seeds(update, num_seeds, seed_batching)
  row_sharding = None if mesh is None else NamedSharding(mesh, PartitionSpec(parallel.DATA_AXIS))
  on_cpu = (jax.default_backend() if mesh is None else mesh.devices.flat[0].platform) == "cpu"

  def batch_of(data, rows_or_batch):
    if placement == "host":
      return rows_or_batch
    if num_seeds:
      return jax.vmap(gather, in_axes=(None, 0, None))(data, rows_or_batch, num_tasks)
    batch = gather(data, rows_or_batch, num_tasks)
    if row_sharding is not None:
      batch = jax.lax.with_sharding_constraint(batch, row_sharding)
    return batch

  def dispatch(state, first_bad_step, data, rows_or_batches):
    def body(carry, rows_or_batch):
      state, first_bad_step = carry
      state, metrics = update(state, batch_of(data, rows_or_batch))
      return (state, _track_nonfinite(first_bad_step, metrics, state.step)), metrics

    # XLA:CPU runs the convolutions of a while loop's body ~30x slower than the same ones
    # outside a loop (jax 0.11, measured on 2 cores: 2.7 s vs 0.09 s per small-conv BC step;
    # jax-ml/jax#12868; even lax.scan(unroll=True) keeps a loop of one trip), so K = 1 and every
    # K on CPU are written out update by update; accelerators scan (one compile of the body).
    count = jax.tree.leaves(rows_or_batches)[0].shape[0]
    if count == 1 or on_cpu:
      carry = (state, first_bad_step)
      for k in range(count):
        carry, metrics = body(carry, jax.tree.map(lambda leaf: leaf[k], rows_or_batches))
      return *carry, metrics
    (state, first_bad_step), metrics = jax.lax.scan(body, (state, first_bad_step),
                                                    rows_or_batches)
    return state, first_bad_step, jax.tree.map(lambda leaf: leaf[-1], metrics)

  if mesh is None:
    jitted = jax.jit(dispatch, donate_argnums=(0, 1))
  else:
    replicated = parallel.replicated(mesh)
    jitted = jax.jit(dispatch, donate_argnums=(0, 1),
                     out_shardings=(parallel.state_shardings(state, mesh), replicated,
                                    replicated))
  _DISPATCHES[key] = jitted
  return jitted


def first_bad_record(metric_names: Sequence[str], mesh: Mesh | None) -> dict:
  """The initial non-finite record: -1 (never) for every metric, on the device(s)."""
  return jax.device_put({name: np.int32(-1) for name in metric_names},
                        None if mesh is None else parallel.replicated(mesh))


def metric_names(agent_config, state, example: Batch) -> list[str]:
  """The names of the metrics the update returns, from its abstract evaluation (no compile)."""
  update = functools.partial(get_agent(agent_config.kind).update, config=agent_config)
  _, metrics = jax.eval_shape(update, state, example)
  return list(metrics)


class Draws(NamedTuple):
  """K batches drawn on the host: what the dispatch consumes, and each run's data metrics of the
  last batch (host floats)."""

  rows_or_batches: object
  data_metrics: list[dict[str, float]]


def draw(mixers: Sequence[BatchMixer], count: int, *, placement: str,
         offsets: dict[str, int] | None, vmapped: bool, mesh: Mesh | None) -> Draws:
  """`count` batches from every run's mixer, stacked (K, [S,] B, ...) and copied to the device(s)
  in one transfer: row indices into `build_device_rows`' arrays ("device") or whole batches
  ("host")."""
  steps, data_metrics = [], None
  for _ in range(count):
    if placement == "device":
      drawn = [mixer.next_rows() for mixer in mixers]
      per_run = [np.concatenate([rows + offsets[name] for name, rows in part.items()])
                 .astype(np.int32) for part, _ in drawn]
    else:
      drawn = [mixer.next() for mixer in mixers]
      per_run = [batch for batch, _ in drawn]
    steps.append(stack_trees(per_run, np) if vmapped else per_run[0])
    data_metrics = [metrics for _, metrics in drawn]
  stacked = stack_trees(steps, np)
  if mesh is None:
    return Draws(jax.device_put(stacked), data_metrics)
  # (K, B, ...): rows split over "data", the K axis whole.
  sharding = NamedSharding(mesh, PartitionSpec(None, parallel.DATA_AXIS))
  if jax.process_count() == 1:
    return Draws(jax.device_put(stacked, sharding), data_metrics)
  return Draws(jax.tree.map(
      lambda leaf: jax.make_array_from_process_local_data(
          sharding, leaf, (leaf.shape[0], leaf.shape[1] * jax.process_count()) + leaf.shape[2:]),
      stacked), data_metrics)
