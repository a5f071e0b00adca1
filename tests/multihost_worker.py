"""One of 2 processes (2 CPU devices each) that exercise ptr_jax.parallel's multi-host paths.

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python tests/multihost_worker.py PORT ID WORKDIR

Both processes join one jax.distributed run on localhost:PORT (CPU collectives over gloo), build
one 4-device mesh, and each feeds only its share: its own episodes (process_share), its part of
the exact prior count (host_mixer), its rows of the global batch (shard_batch), its devices' part
of a sharded prior set (shard_transitions). A small least-squares step stands in for the agent
update (the CQL update is checked against one device in parallel_worker.py). Then both train the
smoke PTR config of `test_train.sim_experiment_config(WORKDIR)` (its data files written there by
the test first) through `training_data.experiment_data` and `train.train`: 4 steps in
WORKDIR/whole, and 2 steps in WORKDIR/cut resumed to 4 with fresh samplers, as a restarted command
would. Prints one JSON line.
"""

from __future__ import annotations

import functools
import json
import os
import pathlib
import sys

import jax

jax.config.update("jax_cpu_collectives_implementation", "gloo")

import jax.numpy as jnp  # noqa: E402
import ml_collections  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from ptr_jax import device_data, host_shares, parallel, train, training_data  # noqa: E402
from ptr_jax.data import (InMemoryDataset, MixingSchedule, TaskVocabulary,  # noqa: E402
                          TransitionConfig)
from tests import test_train  # noqa: E402
from tests.data.toy_bridge import make_episode  # noqa: E402

GLOBAL_BATCH = 12
TAU = 0.6  # each host's floor(6 * 0.6) = 3 would lose a row of floor(12 * 0.6) = 7


def count_prior(tasks: jax.Array, mesh) -> int:
  """Rows of task 0 in a global (sharded) one-hot array, summed on the devices."""
  count = jax.jit(lambda t: jnp.sum(jnp.argmax(t, axis=1) == 0),
                  out_shardings=parallel.replicated(mesh))(tasks)
  return int(count)


def update(state, batch):
  """A least-squares step on the global batch: w <- w - 0.1 * mean(x x^T w)."""
  x = batch.states[:, :2]
  gradient = x.T @ (x @ state["w"]) / x.shape[0]
  return (dict(w=state["w"] - 0.1 * gradient, step=state["step"] + 1,
               rng=jax.random.split(state["rng"])[0]),
          {"rows": jnp.float32(x.shape[0])})


def train_whole_and_resumed(workdir: str) -> dict:
  """Trains the smoke config on both hosts, uninterrupted and cut + resumed; compares the final
  parameters (this host's copy)."""
  config, _ = test_train.sim_experiment_config(pathlib.Path(workdir))
  config.mesh.update(num_devices=0, multi_host=True)

  def run(name: str, num_steps: int):
    config.pretrain.num_steps = num_steps
    data, _ = training_data.experiment_data(config)  # fresh samplers, this host's episodes
    return train.train(config, os.path.join(workdir, name), data=data, progress=False)

  whole = run("whole", 4)
  run("cut", 2)
  resumed = run("cut", 4)
  whole_leaves, resumed_leaves = ([np.asarray(leaf.addressable_shards[0].data)
                                   for leaf in jax.tree.leaves(result.state.params)]
                                  for result in (whole, resumed))
  return dict(train_steps=[whole.step, resumed.step],
              whole_vs_resumed=max(float(np.max(np.abs(a - b)))
                                   for a, b in zip(whole_leaves, resumed_leaves)),
              params_sum=float(sum(np.sum(leaf, dtype=np.float64) for leaf in whole_leaves)))


def main(argv):
  port, process_id, workdir = int(argv[1]), int(argv[2]), argv[3]
  assert parallel.initialize_distributed(ml_collections.ConfigDict(dict(
      multi_host=True, coordinator_address=f"localhost:{port}", num_processes=2,
      process_id=process_id)))
  mesh = parallel.make_mesh()
  vocab = TaskVocabulary(("prior task", "target task"))
  transition = TransitionConfig(image_size=8)
  prior = InMemoryDataset.from_episodes(
      [make_episode(i, "sim", "k", "t", "prior task", 3 + i, image_size=8) for i in range(8)],
      vocab=vocab, config=transition)
  target = InMemoryDataset.from_episodes(
      [make_episode(20 + i, "sim", "k", "t", "target task", 5, image_size=8) for i in range(4)],
      vocab=vocab, config=transition)
  my_prior = host_shares.process_share(prior)
  mixer = host_shares.host_mixer(my_prior.sampler(process_id),
                              host_shares.process_share(target).sampler(process_id),
                              MixingSchedule.joint(TAU), GLOBAL_BATCH, vocab)
  local, data_metrics = mixer.next()
  global_batch = parallel.shard_batch(local, mesh)

  state = parallel.put_state(dict(w=jnp.eye(2), step=jnp.zeros((), jnp.int32),
                                  rng=jax.random.key(0)), mesh)
  step = parallel.jit_update(update, mesh, state)
  state, metrics = step(state, global_batch)

  data = device_data.shard_transitions(my_prior, target, mesh)
  sample = jax.jit(functools.partial(device_data.sample_sharded_batch, mesh=mesh, batch_size=8,
                                     prior_count=5, num_tasks=vocab.size))
  sampled = sample(data, jax.random.key(1))
  print(json.dumps(dict(
      process_id=process_id, num_devices=jax.device_count(),
      local_devices=jax.local_device_count(), mesh_size=mesh.size,
      my_episodes=list(my_prior.episode_keys),
      local_rows=int(local.rewards.shape[0]), local_prior=int(data_metrics["data/prior_count"]),
      local_states=np.asarray(local.states[:, :2]).tolist(),
      global_shape=list(global_batch.states.shape),
      global_prior=count_prior(global_batch.tasks, mesh),
      metrics={key: float(value) for key, value in metrics.items()},
      w=np.asarray(state["w"].addressable_shards[0].data).tolist(), step=int(state["step"]),
      sharded_prior_rows=int(data.prior.images.shape[0]),
      sampled_rows=int(sampled.tasks.shape[0]), sampled_prior=count_prior(sampled.tasks, mesh),
      **train_whole_and_resumed(workdir))), flush=True)
  jax.distributed.shutdown()


if __name__ == "__main__":
  main(sys.argv)
