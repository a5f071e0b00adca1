"""Data parallelism (ptr_jax.parallel): 4 simulated devices against 1, checkpoints across device
counts, host shares and exact mixing counts per global batch, train() on 4 devices from the
config switch (config.mesh) against 1, and train() on 2 processes (2 hosts) with exact resume.

The 4-device checks need XLA_FLAGS=--xla_force_host_platform_device_count=4 before jax starts, so
they run in one subprocess (tests/parallel_worker.py) whose JSON results the tests below read;
this process keeps the suite's single device.
"""

import functools
import json
import os
import socket
import subprocess
import sys

import jax
import ml_collections
import numpy as np
import pytest

from experiments.configs import ptr_sim
from ptr_jax import checkpoints, host_shares, parallel, train, training_data
from ptr_jax.agents import cql
from ptr_jax.data import InMemoryDataset, MixingSchedule, TaskVocabulary, TransitionConfig
from tests import conftest, parallel_worker, test_train
from tests.data.toy_bridge import make_episode

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
  """The same state trained NUM_STEPS steps on 4 devices (the worker) and on 1 (here), at once.

  Returns (worker results, workdir, reference) where reference holds this process's metrics,
  states after steps 1 and NUM_STEPS, and "train": the TrainResult of train_config(1).
  """
  config = conftest.tiny_cql_config()
  state = cql.create(config, jax.random.key(7), conftest.random_batch())
  workdir = str(tmp_path_factory.mktemp("parallel"))
  one_device = os.path.join(workdir, "one_device")
  checkpoints.save(one_device, state, step=0, metadata=parallel_worker.checkpoint_metadata(config),
                   data_state=None)
  parallel_worker.save_leaves(one_device + ".npz", state)
  env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT,
             XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") +
                        f" --xla_force_host_platform_device_count={parallel_worker.NUM_DEVICES}"
                        ).strip())
  process = subprocess.Popen([sys.executable, os.path.join(ROOT, "tests", "parallel_worker.py"),
                              workdir], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
  try:
    update = jax.jit(functools.partial(cql.update, config=config), donate_argnums=0)
    reference = dict(metrics=[])
    for i in range(parallel_worker.NUM_STEPS):
      # It donates the state it is given: a copy keeps reference[f"step{i}"] readable.
      state, metrics = update(jax.tree.map(lambda leaf: leaf.copy(), state),
                              parallel_worker.batch(i))
      reference["metrics"].append({key: float(value) for key, value in metrics.items()})
      reference[f"step{i + 1}"] = state
    reference["train"] = train.train(parallel_worker.train_config(1),
                                     os.path.join(workdir, "train"), data=test_train.make_data(),
                                     progress=False)
    stdout, stderr = process.communicate(timeout=600)
  finally:
    if process.poll() is None:
      process.kill()
  if process.returncode != 0:
    pytest.fail(f"parallel_worker.py exited {process.returncode}:\n{stderr[-4000:]}")
  return json.loads(stdout.strip().splitlines()[-1]), workdir, reference


def relative_difference(metrics, expected) -> float:
  """Max over keys of |a - b| / max(1, |b|)."""
  assert sorted(metrics) == sorted(expected)
  return max(abs(metrics[key] - expected[key]) / max(1.0, abs(expected[key])) for key in expected)


def test_four_devices_match_one_device(runs):
  results, workdir, reference = runs
  assert results["num_devices"] == 4
  # Only the order of float reductions differs between the two runs.
  for step, (metrics, expected) in enumerate(zip(results["metrics"], reference["metrics"])):
    assert relative_difference(metrics, expected) < 1e-4, f"step {step + 1}: {metrics} {expected}"
  step1 = os.path.join(workdir, "four_devices_step1.npz")
  last = os.path.join(workdir, f"four_devices_step{parallel_worker.NUM_STEPS}.npz")
  assert parallel_worker.max_leaf_difference(step1, reference["step1"]) < 1e-5
  assert parallel_worker.max_leaf_difference(
      last, reference[f"step{parallel_worker.NUM_STEPS}"]) < 1e-4
  assert results["state_replicated"] and results["metrics_replicated"]


def test_augmentation_matches_one_device_and_differs_across_shards(runs):
  results, _, _ = runs
  assert results["augment_rows_distinct"]
  assert results["augment_difference"] < 1e-5


def test_sharded_step_compiles_once(runs):
  results, _, _ = runs
  # NUM_STEPS steps from a restored state, then one from put_state: one XLA compilation.
  assert results["step_compiles"] == [1] + [0] * parallel_worker.NUM_STEPS
  assert results["repeat_step"] == 1
  assert relative_difference(results["repeat_metrics"], results["metrics"][0]) < 1e-6


def test_checkpoint_from_one_device_restores_on_four(runs):
  results, _, _ = runs
  assert results["restored_from_one_device"] == 0.0
  assert results["restored_replicated"]


def test_checkpoint_from_four_devices_restores_on_one(runs):
  _, workdir, reference = runs
  four_devices = os.path.join(workdir, "four_devices")
  dump = os.path.join(workdir, f"four_devices_step{parallel_worker.NUM_STEPS}.npz")
  # The notebook path: no template, the state rebuilt from the checkpoint's metadata.
  restored, metadata, _ = checkpoints.restore(four_devices)
  assert metadata["step"] == parallel_worker.NUM_STEPS
  assert parallel_worker.max_leaf_difference(dump, restored) == 0.0
  assert {device for leaf in jax.tree.leaves(restored) for device in leaf.devices()} == {
      jax.devices()[0]}
  # The trainer's path: onto a (1-device) mesh.
  template = reference["step1"]
  restored, _, _ = checkpoints.restore(
      four_devices, template, shardings=parallel.state_shardings(template, parallel.make_mesh(1)))
  assert parallel_worker.max_leaf_difference(dump, restored) == 0.0
  assert int(restored.step) == parallel_worker.NUM_STEPS


def test_training_on_four_devices_from_the_config_switch_matches_one_device(runs):
  results, workdir, reference = runs
  assert results["train_step"] == reference["train"].step == parallel_worker.TRAIN_STEPS
  assert parallel_worker.max_leaf_difference(os.path.join(workdir, "train_four_devices.npz"),
                                             reference["train"].state) < 1e-4
  assert results["train_replicated"]
  # Stopped at step 2 and resumed on 4 devices: exactly the uninterrupted 4-device run.
  assert results["train_resumed_difference"] == 0.0
  assert results["train_resume_compiles"] == 0  # the resumed run reused the fresh runs' step
  assert "batch_size=6 is not divisible by the 4 devices" in results["train_indivisible_error"]


def test_training_checkpointed_on_four_devices_resumes_on_one(runs):
  _, workdir, reference = runs
  half = os.path.join(workdir, "train_half")
  assert checkpoints.latest_step(half) == parallel_worker.TRAIN_STEPS // 2
  resumed = train.train(parallel_worker.train_config(1), half, data=test_train.make_data(),
                        progress=False)
  assert resumed.step == parallel_worker.TRAIN_STEPS
  assert {device for leaf in jax.tree.leaves(resumed.state) for device in leaf.devices()} == {
      jax.devices()[0]}
  dump = os.path.join(workdir, "train_resumed_on_one.npz")
  parallel_worker.save_leaves(dump, resumed.state)
  assert parallel_worker.max_leaf_difference(dump, reference["train"].state) < 1e-4


def test_sharded_dataset_keeps_exact_global_mixing(runs):
  results, _, _ = runs
  assert results["prior_counts"] == results["expected_prior_counts"]
  assert results["rows_real"], "a sampled row is not a real transition (padding or a bad s')"
  assert results["rows_local"], "a device drew a prior row held by another device"
  assert results["prior_bytes_per_device"] < results["prior_bytes_total"] / 2
  # Sampling inside the jitted step: exact counts, one compilation per prior count.
  assert results["sampled_update_prior_rows"] == [16, 16, 11, 11]
  assert results["sampled_update_traces"] == 2
  assert results["sampled_update_replicated"]


def test_indivisible_batch_is_refused(runs):
  results, _, _ = runs
  assert results["indivisible_batch_refused"]


@pytest.fixture(scope="module")
def two_hosts(tmp_path_factory):
  """(per-host JSON results, workdir) of the two multihost_worker.py processes."""
  workdir = tmp_path_factory.mktemp("two_hosts")
  test_train.sim_experiment_config(workdir)  # the data files, written once before both read them
  with socket.socket() as probe:  # a free port for the coordinator
    probe.bind(("localhost", 0))
    port = probe.getsockname()[1]
  env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT,
             XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") +
                        " --xla_force_host_platform_device_count=2").strip())
  processes = [subprocess.Popen([sys.executable, os.path.join(ROOT, "tests", "multihost_worker.py"),
                                 str(port), str(i), str(workdir)], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True) for i in range(2)]
  outputs = []
  try:
    for process in processes:
      stdout, stderr = process.communicate(timeout=300)
      if process.returncode != 0:
        pytest.fail(f"multihost_worker.py exited {process.returncode}:\n{stderr[-4000:]}")
      outputs.append(json.loads(stdout.strip().splitlines()[-1]))
  finally:
    for process in processes:
      if process.poll() is None:
        process.kill()
  return sorted(outputs, key=lambda out: out["process_id"]), workdir


def test_two_hosts_feed_one_global_batch(two_hosts):
  hosts, _ = two_hosts
  for host in hosts:
    assert (host["num_devices"], host["local_devices"], host["mesh_size"]) == (4, 2, 4)
    assert host["local_rows"] == 6 and host["global_shape"] == [12, 7]
    assert host["global_prior"] == MixingSchedule.joint(0.6).prior_count(0, 12) == 7
    assert host["sampled_rows"] == 8 and host["sampled_prior"] == 5
    assert host["sharded_prior_rows"] % 4 == 0 and host["step"] == 1
  episodes = [set(host["my_episodes"]) for host in hosts]
  assert not episodes[0] & episodes[1] and len(episodes[0] | episodes[1]) == 8
  assert [host["local_prior"] for host in hosts] == [4, 3]  # floor(6 * 0.6) = 3 each would give 6
  # The step saw the hosts' shares stacked in process order: w = I - 0.1 * x^T x / 12.
  x = np.concatenate([np.asarray(host["local_states"]) for host in hosts])
  expected = np.eye(2) - 0.1 * x.T @ x / 12
  for host in hosts:
    np.testing.assert_allclose(host["w"], expected, rtol=1e-5, atol=1e-5)
    assert host["metrics"]["rows"] == 12


def test_two_hosts_train_and_resume_exactly(two_hosts):
  hosts, workdir = two_hosts
  for host in hosts:
    assert host["train_steps"] == [4, 4]
    # Cut at step 2 and restarted with fresh samplers: every host's sampler positions came back
    # from the checkpoint, so the resumed run drew the uninterrupted run's batches.
    assert host["whole_vs_resumed"] == 0.0
  assert hosts[0]["params_sum"] == hosts[1]["params_sum"]  # one replicated state
  saved = checkpoints.restore(os.path.join(workdir, "cut"))[2]
  assert [set(host) for host in saved["hosts"]] == [{"step", "prior", "target"}] * 2
  assert saved["hosts"][0] != saved["hosts"][1]  # each host's own stream


def test_a_two_host_checkpoint_resumes_on_one_host(two_hosts, caplog):
  _, workdir = two_hosts
  config, _ = test_train.sim_experiment_config(workdir)
  config.pretrain.num_steps = 6
  with caplog.at_level("WARNING"):
    result = train.train(config, os.path.join(workdir, "whole"),
                         data=training_data.experiment_data(config)[0], progress=False)
  assert result.step == 6 and checkpoints.latest_step(os.path.join(workdir, "whole")) == 6
  assert "written by 2 host(s), this run has 1" in caplog.text


def test_host_data_state_picks_this_hosts_stream():
  one = {"step": 4, "prior": {"p": 1}, "target": None}
  two = {"hosts": [one, {**one, "prior": {"p": 2}}]}
  assert host_shares.host_data_state(one, process_index=0, process_count=1) == one
  assert host_shares.host_data_state(two, process_index=1, process_count=2)["prior"] == {"p": 2}
  assert host_shares.host_data_state(two, process_index=0, process_count=1) is None
  assert host_shares.host_data_state(one, process_index=1, process_count=2) is None
  assert host_shares.checkpoint_data_state(one) is one  # one process: stored as it is


def test_single_device_stays_the_default():
  assert parallel.mesh_from_config(None) is None
  assert parallel.mesh_from_config(ptr_sim.get_config("ptr").mesh) is None
  assert parallel.mesh_from_config(ml_collections.ConfigDict(
      dict(num_devices=1, multi_host=False))) is None
  assert parallel.mesh_from_config(ml_collections.ConfigDict(
      dict(num_devices=0, multi_host=False))).size == jax.device_count()
  assert not parallel.initialize_distributed(ml_collections.ConfigDict(dict(multi_host=False)))
  with pytest.raises(ValueError, match="num_devices"):
    parallel.make_mesh(jax.device_count() + 1)


def test_split_balanced_is_a_balanced_partition():
  lengths = [30, 35, 80, 31, 40, 33, 36, 39, 38, 32, 34]
  groups = host_shares.split_balanced(lengths, 4)
  assert sorted(p for group in groups for p in group) == list(range(len(lengths)))
  totals = [sum(lengths[p] for p in group) for group in groups]
  assert max(totals) - min(totals) <= max(lengths)
  assert groups == host_shares.split_balanced(lengths, 4)  # every host computes the same split
  with pytest.raises(ValueError, match="at least one whole episode"):
    host_shares.split_balanced([5, 6], 3)


def test_host_shares_cover_the_data_once():
  vocab = TaskVocabulary(("pick cube",))
  dataset = InMemoryDataset.from_episodes(
      [make_episode(i, "sim", "kitchen", "t", "pick cube", 3 + i % 4, image_size=8)
       for i in range(9)], vocab=vocab, config=TransitionConfig(image_size=8))
  shares = [host_shares.process_share(dataset, process_index=i, process_count=4) for i in range(4)]
  assert sorted(key for share in shares for key in share.episode_keys) == sorted(
      dataset.episode_keys)
  assert sum(share.num_transitions for share in shares) == dataset.num_transitions
  for share in shares:  # s' stays inside the host's own rows, at the step after
    assert np.all(share.next_rows < share.num_transitions)
    steps = share.states[:, 1]
    moved = share.next_rows != np.arange(share.num_transitions)
    np.testing.assert_array_equal(share.states[share.next_rows[moved], 1], steps[moved] + 1)
  records = list("abcdefghi")
  lengths = np.diff(dataset.episode_starts).tolist()
  assert sorted(sum((host_shares.host_share(records, lengths, process_index=i, process_count=4)
                     for i in range(4)), [])) == records


@pytest.mark.parametrize("tau", [0.9, 0.7, 0.29, 1.0, 0.0])
@pytest.mark.parametrize("global_batch", [64, 8, 100])
def test_host_mixers_add_up_to_exact_global_counts(tau, global_batch):
  vocab = TaskVocabulary(("prior task", "target task"))
  prior = InMemoryDataset.from_episodes(
      [make_episode(i, "sim", "kitchen", "t", "prior task", 4, image_size=8) for i in range(4)],
      vocab=vocab, config=TransitionConfig(image_size=8))
  target = InMemoryDataset.from_episodes(
      [make_episode(10 + i, "sim", "kitchen", "t", "target task", 5, image_size=8)
       for i in range(4)], vocab=vocab, config=TransitionConfig(image_size=8))
  schedule = MixingSchedule.finetuning(tau=tau, start_step=1)
  mixers = [host_shares.host_mixer(
      host_shares.process_share(prior, process_index=i, process_count=4).sampler(i),
      host_shares.process_share(target, process_index=i, process_count=4).sampler(100 + i),
      schedule, global_batch, vocab, process_index=i, process_count=4) for i in range(4)]
  for step in range(2):  # step 0 prior only, step 1 the tau mixture
    shares = [mixer.next()[0] for mixer in mixers]
    assert all(share.rewards.shape[0] == global_batch // 4 for share in shares)
    prior_rows = sum(int(np.sum(share.tasks.argmax(axis=1) == 0)) for share in shares)
    assert prior_rows == schedule.prior_count(step, global_batch)
  with pytest.raises(ValueError, match="not divisible"):
    host_shares.host_mixer(None, None, schedule, 10, vocab, process_index=0, process_count=4)
