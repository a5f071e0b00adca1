"""The 4-device half of tests/test_parallel.py, run in a subprocess of its own.

XLA_FLAGS=--xla_force_host_platform_device_count=4 must be set before jax initialises, while the
rest of the suite shares one pytest process with 1 device; so the test starts

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/parallel_worker.py WORKDIR

while it trains the same state on its own single device. The worker restores WORKDIR/one_device (the
state the test saved on 1 device) onto 4 devices, takes NUM_STEPS data-parallel steps on the
global batches `batch(i)`, writes what the test compares (WORKDIR/four_devices_step*.npz, a
checkpoint WORKDIR/four_devices) and prints one JSON line of results. Any failure exits non-zero.
It also runs `train.train` from `train_config(NUM_DEVICES)` (the config switch), whose final
state the test compares with the same run on 1 device, and leaves a 4-device run stopped at step
TRAIN_STEPS / 2 (WORKDIR/train_half) for the test to resume on 1 device.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from experiments.configs import ptr_sim  # noqa: E402
from ptr_jax import (checkpoints, compatibility, device_data, host_shares, parallel,  # noqa: E402
                     train)
from ptr_jax.agents import cql  # noqa: E402
from ptr_jax.agents.augment import augment  # noqa: E402
from ptr_jax.data import InMemoryDataset, TaskVocabulary, TransitionConfig  # noqa: E402
from ptr_jax.types import ActionBounds  # noqa: E402
from tests import conftest, test_train  # noqa: E402
from tests.data.toy_bridge import make_episode  # noqa: E402

NUM_DEVICES = 4
NUM_STEPS = 3
TRAIN_STEPS = 4


def train_config(num_devices: int, num_steps: int = TRAIN_STEPS):
  """The ptr_sim smoke config at test_train's scale (its tiny agent, 16x16 images, batch 8, a
  checkpoint every 2 steps) with mesh.num_devices = num_devices."""
  config = ptr_sim.get_config("ptr,smoke")
  config.agent = conftest.tiny_cql_config()  # the update test_train compiles
  config.data.image_size = conftest.IMAGE_SIZE
  config.pretrain.update(num_steps=num_steps, batch_size=test_train.BATCH_SIZE, log_every=2,
                         checkpoint_every=2)
  config.mesh.num_devices = num_devices
  return config


def batch(step: int):
  """Global batch `step` (0-based), the same in both processes."""
  return conftest.random_batch(seed=100 + step)


# Checkpoints go through ptr_jax.checkpoints; the leaf dumps (.npz) let the other process check a
# state against this one, leaf by leaf.


def checkpoint_metadata(config) -> dict:
  """The metadata `checkpoints.save` requires, for the tiny test agent."""
  return dict(agent_config=compatibility.config_to_json(config),
              vocab=TaskVocabulary(tuple(f"task {i}" for i in range(conftest.NUM_TASKS))).to_dict(),
              action_bounds=compatibility.action_bounds_to_json(ActionBounds()),
              image_size=conftest.IMAGE_SIZE)


def state_leaves(state) -> list[np.ndarray]:
  """Every leaf as numpy (typed keys as their key data), in tree order."""
  state = state.replace(rng=jax.random.key_data(state.rng))
  return [np.asarray(leaf) for leaf in jax.tree.leaves(state)]


def save_leaves(path: str, state) -> None:
  np.savez(path, *state_leaves(state))


def max_leaf_difference(path: str, state) -> float:
  """Max |a - b| over all leaves of `state` and the dump at `path` (inf on a structure mismatch)."""
  with np.load(path) as saved:
    expected = [saved[f"arr_{i}"] for i in range(len(saved.files))]
  actual = state_leaves(state)
  if len(actual) != len(expected) or any(a.shape != e.shape for a, e in zip(actual, expected)):
    return float("inf")
  return max(float(np.max(np.abs(a.astype(np.float64) - e.astype(np.float64)), initial=0.0))
             for a, e in zip(actual, expected))


def on_all_devices(tree) -> bool:
  """Every leaf a NamedSharding over the 4 devices, replicated."""
  return all(isinstance(leaf.sharding, jax.sharding.NamedSharding)
             and leaf.sharding.is_fully_replicated and len(leaf.sharding.device_set) == NUM_DEVICES
             for leaf in jax.tree.leaves(tree))


def check_update(workdir: str) -> dict:
  """Restore a 1-device checkpoint onto 4 devices, train, dump, save; count compilations."""
  config = conftest.tiny_cql_config()
  mesh = parallel.make_mesh(NUM_DEVICES)
  one_device = os.path.join(workdir, "one_device")
  host_state, _, _ = checkpoints.restore(one_device)  # on device 0, template from the metadata
  sharded, _, _ = checkpoints.restore(one_device, host_state,
                                      shardings=parallel.state_shardings(host_state, mesh))
  results = dict(restored_from_one_device=max_leaf_difference(one_device + ".npz", sharded),
                 restored_replicated=on_all_devices(sharded))

  compiles = []  # every XLA compilation in this process
  jax.monitoring.register_event_duration_secs_listener(
      lambda event, seconds, **kwargs: compiles.append(event)
      if event == "/jax/core/compile/backend_compile_duration" else None)
  # The data-parallel step on the mesh (what the trainer's dispatch scans over).
  jitted = parallel.jit_update(functools.partial(cql.update, config=config), mesh, host_state)
  step_compiles, metrics_per_step = [], []  # compilations during each step call

  def step(state, global_batch):
    before = len(compiles)
    out = jitted(state, global_batch)
    step_compiles.append(len(compiles) - before)
    return out

  for i in range(NUM_STEPS):
    sharded, metrics = step(sharded, parallel.shard_batch(batch(i), mesh))
    metrics_per_step.append({key: float(value) for key, value in metrics.items()})
    if i in (0, NUM_STEPS - 1):
      save_leaves(os.path.join(workdir, f"four_devices_step{i + 1}.npz"), sharded)
  results.update(metrics=metrics_per_step, state_replicated=on_all_devices(sharded),
                 metrics_replicated=on_all_devices(metrics))

  four_devices = os.path.join(workdir, "four_devices")
  checkpoints.save(four_devices, sharded, step=NUM_STEPS, metadata=checkpoint_metadata(config),
                   data_state=None)
  # A state placed by put_state (not restored) reuses the executable and repeats step 1.
  again, metrics = step(parallel.put_state(host_state, mesh), parallel.shard_batch(batch(0), mesh))
  results.update(repeat_metrics={key: float(value) for key, value in metrics.items()},
                 repeat_step=int(again.step), step_compiles=step_compiles)
  try:
    parallel.shard_batch(conftest.random_batch(batch_size=6), mesh)
    results["indivisible_batch_refused"] = False
  except ValueError:
    results["indivisible_batch_refused"] = True
  return results


def check_augment_randomness() -> dict:
  """Identical images on every shard get distinct augmentations, the same as on 1 device."""
  config = conftest.tiny_cql_config().augment
  images = np.repeat(conftest.random_batch(batch_size=1).images, 8, axis=0)
  mesh = parallel.make_mesh(NUM_DEVICES)
  run = functools.partial(augment, config=config)
  sharded = jax.jit(run, in_shardings=(parallel.replicated(mesh), parallel.batch_sharding(mesh)))(
      jax.random.key(3), images)
  single = np.asarray(jax.jit(run)(jax.random.key(3), images))
  sharded = np.asarray(sharded)
  flat = sharded.reshape(len(sharded), -1)
  distinct = all(not np.array_equal(flat[i], flat[j])
                 for i in range(len(flat)) for j in range(i))
  return dict(augment_rows_distinct=distinct,
              augment_difference=float(np.max(np.abs(sharded - single))))


def check_sharded_dataset() -> dict:
  """A prior set split over the devices: exact global mixing counts, real rows, local draws."""
  transition = TransitionConfig(image_size=8)
  vocab = TaskVocabulary(("pick cube", "sort bins"))
  prior = InMemoryDataset.from_episodes(
      [make_episode(i, "sim", "kitchen", "t", "pick cube", 3 + i, image_size=8) for i in range(7)],
      vocab=vocab, config=transition)
  target = InMemoryDataset.from_episodes(
      [make_episode(20 + i, "sim", "kitchen", "t", "sort bins", 6, image_size=8) for i in range(2)],
      vocab=vocab, config=transition)
  mesh = parallel.make_mesh(NUM_DEVICES)
  data = device_data.shard_transitions(prior, target, mesh)
  groups = host_shares.split_balanced(np.diff(prior.episode_starts).tolist(), NUM_DEVICES)
  device_episodes = [{int(prior.states[prior.episode_starts[p], 0]) for p in group}
                     for group in groups]
  both = {"prior": prior, "target": target}
  row_of = {name: {(int(s[0]), int(s[1])): row for row, s in enumerate(ds.states)}
            for name, ds in both.items()}
  results = dict(prior_counts=[], expected_prior_counts=[], rows_real=True, rows_local=True,
                 prior_bytes_per_device=int(data.prior.images.addressable_shards[0].data.nbytes),
                 prior_bytes_total=int(prior.images.nbytes))
  for batch_size, prior_count in ((16, 11), (16, 14), (8, 0), (8, 8), (12, 7)):
    sample = jax.jit(functools.partial(device_data.sample_sharded_batch, mesh=mesh,
                                       batch_size=batch_size, prior_count=prior_count,
                                       num_tasks=vocab.size))
    for seed in range(3):
      sampled = jax.device_get(sample(data, jax.random.key(seed)))
      task_ids = sampled.tasks.argmax(axis=1)
      results["prior_counts"].append(int(np.sum(task_ids == 0)))
      results["expected_prior_counts"].append(prior_count)
      local_batch = batch_size // NUM_DEVICES
      for i, proprio in enumerate(sampled.states):
        name = "prior" if task_ids[i] == 0 else "target"
        row = row_of[name].get((int(proprio[0]), int(proprio[1])))
        expected = both[name].rows(np.asarray([row])) if row is not None else None
        if expected is None or not all(np.array_equal(value[i], getattr(expected, field)[0])
                                       for field, value in sampled._asdict().items()):
          results["rows_real"] = False
        if name == "prior" and int(proprio[0]) not in device_episodes[i // local_batch]:
          results["rows_local"] = False

  # The whole step on the devices: sample, then update (a counter stands in for the agent).
  traces = []

  def count_prior_rows(state, sampled):
    traces.append(None)
    prior_rows = jnp.sum(sampled.tasks[:, 0])
    return dict(prior_rows=state["prior_rows"] + prior_rows), {"prior_rows": prior_rows}

  state = parallel.put_state(dict(prior_rows=jnp.zeros(())), mesh)
  step = device_data.jit_sampled_update(count_prior_rows, mesh, state, batch_size=16,
                                     num_tasks=vocab.size)
  per_step = []
  for i, prior_count in enumerate((16, 16, 11, 11)):  # pre-training, then tau = 0.7
    state, metrics = step(state, data, jax.random.fold_in(jax.random.key(5), i), prior_count)
    per_step.append(float(metrics["prior_rows"]))
  results.update(sampled_update_prior_rows=per_step, sampled_update_traces=len(traces),
                 sampled_update_replicated=on_all_devices(state))
  return results


def check_train(workdir: str) -> dict:
  """train() on 4 devices from the config switch: a whole run, and one stopped halfway (copied
  for the test to resume on 1 device) that resumes here on 4 devices."""
  whole = train.train(train_config(NUM_DEVICES), os.path.join(workdir, "train_four_devices"),
                      data=test_train.make_data(), progress=False)
  save_leaves(os.path.join(workdir, "train_four_devices.npz"), whole.state)
  half = os.path.join(workdir, "train_half_four_devices")
  train.train(train_config(NUM_DEVICES, TRAIN_STEPS // 2), half, data=test_train.make_data(),
              progress=False)
  shutil.copytree(half, os.path.join(workdir, "train_half"))
  compiles = []  # XLA compilations from here on
  jax.monitoring.register_event_duration_secs_listener(
      lambda event, seconds, **kwargs: compiles.append(event)
      if event == "/jax/core/compile/backend_compile_duration" else None)
  resumed = train.train(train_config(NUM_DEVICES), half, data=test_train.make_data(),
                        progress=False)
  results = dict(train_step=whole.step, train_replicated=on_all_devices(whole.state),
                 train_resumed_difference=max_leaf_difference(
                     os.path.join(workdir, "train_four_devices.npz"), resumed.state),
                 train_resume_compiles=len(compiles))
  indivisible = train_config(NUM_DEVICES)
  indivisible.pretrain.batch_size = 6
  try:
    train.train(indivisible, os.path.join(workdir, "indivisible"), data=test_train.make_data(),
                progress=False)
    results["train_indivisible_error"] = None
  except ValueError as error:
    results["train_indivisible_error"] = str(error)
  return results


def main(argv):
  if len(argv) != 2:
    raise SystemExit("usage: parallel_worker.py WORKDIR")
  if jax.device_count() != NUM_DEVICES:
    raise SystemExit(f"expected {NUM_DEVICES} devices (XLA_FLAGS=--xla_force_host_platform_"
                     f"device_count={NUM_DEVICES}), got {jax.device_count()}")
  results = dict(num_devices=jax.device_count())
  results.update(check_update(argv[1]))
  results.update(check_augment_randomness())
  results.update(check_sharded_dataset())
  results.update(check_train(argv[1]))
  print(json.dumps(results))


if __name__ == "__main__":
  main(sys.argv)
