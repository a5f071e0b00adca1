"""The training loop: exact resume after a kill, fine-tuning from pre-training, refusals, NaN
stops, metric logging, and the TF-free path. One tiny CQL agent, compiled once for all tests."""

import dataclasses
import datetime
import json
import logging
import os
import signal
import subprocess
import sys
import time

import jax
import ml_collections
import numpy as np
import pytest

from ptr_jax import (checkpoint_writer, checkpoints, dispatch, metrics_writer, report,
                     report_plots, train, training_data, workdirs)
from ptr_jax.policy import load_policy
from ptr_jax.training_data import TrainData, dataset_tasks, joint_vocabulary
from ptr_jax.data import InMemoryDataset, TaskVocabulary, TransitionConfig
from ptr_jax.data.mixing import BatchMixer, MixingSchedule
from tests.conftest import IMAGE_SIZE, heldout_action_mse, tiny_bc_config, tiny_cql_config
from tests.data.toy_bridge import make_episode

BATCH_SIZE = 8
PRIOR_TASKS = ("put_spoon_in_pot", "open_drawer")
TARGET_TASK = "put_carrot_on_plate"
TRANSITIONS = TransitionConfig(image_size=IMAGE_SIZE)
REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def episodes(tasks, first_id: int, length: int = 7, instruction: str = ""):
  return [make_episode(first_id + i, "bridge_data_v2", "toykitchen2", task, instruction, length,
                       image_size=IMAGE_SIZE) for i, task in enumerate(tasks)]


def datasets():
  prior = InMemoryDataset.from_episodes(episodes(PRIOR_TASKS * 2, 0), config=TRANSITIONS)
  target = InMemoryDataset.from_episodes(episodes([TARGET_TASK] * 2, 10), config=TRANSITIONS)
  return prior, target


def make_data(seed: int = 0) -> TrainData:
  """Fresh samplers (they hold the data positions) over the same tiny datasets."""
  prior, target = datasets()
  vocab = joint_vocabulary(dataset_tasks(prior), dataset_tasks(target),
                           num_placeholders=1)
  return TrainData.from_datasets(prior, target, seed=seed, vocab=vocab)


def experiment_config(pretrain_steps: int = 6) -> ml_collections.ConfigDict:
  def phase(num_steps, tau):
    return dict(num_steps=num_steps, batch_size=BATCH_SIZE, tau=tau, log_every=2,
                checkpoint_every=2, max_to_keep=0)
  return ml_collections.ConfigDict(dict(seed=0, agent=tiny_cql_config(),
                                        pretrain=phase(pretrain_steps, 1.0),
                                        finetune=phase(2, 0.5), log=dict(wandb_project="")))


class KillAtStep:
  """A writer that 'kills' the run (KeyboardInterrupt) when asked to log `step`."""

  def __init__(self, step: int):
    self.step = step

  def write(self, step, metrics):
    del metrics
    if step == self.step:
      raise KeyboardInterrupt(f"killed at step {step}")

  def close(self):
    pass


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
  """An uninterrupted 6-step pre-training run, logged by the standard writer."""
  workdir = str(tmp_path_factory.mktemp("pretrain"))
  writer = metrics_writer.make_writer(workdir)
  result = train.train(experiment_config(), workdir, data=make_data(), phase="pretrain",
                       writer=writer, progress=False)
  writer.close()
  return result


def params_of(state):
  return jax.tree.leaves(jax.device_get((state.params, state.opt_states, state.target_params)))


def test_killed_run_resumes_to_the_same_parameters(tmp_path, pretrained):
  workdir = str(tmp_path)
  compiled = dispatch.compiled_dispatch(experiment_config().agent, placement="device",
                                        num_tasks=make_data().vocab.size)
  variants = compiled._cache_size()  # other modules may have compiled other shapes (vocabularies)
  with pytest.raises(KeyboardInterrupt):
    train.train(experiment_config(), workdir, data=make_data(), phase="pretrain",
                writer=KillAtStep(4), progress=False)
  assert checkpoints.latest_step(workdir) == 2  # the kill hit before step 4 was saved
  seconds_at_kill = checkpoints.restore_metadata(workdir)["train_seconds"]

  start = time.perf_counter()
  resumed = train.train(experiment_config(), workdir, data=make_data(), phase="pretrain",
                        writer=None, progress=False)
  resume_seconds = time.perf_counter() - start
  assert resumed.step == 6 and int(resumed.state.step) == 6
  # The phase's wall time adds the killed invocation's (to its last checkpoint) to this one's.
  assert seconds_at_kill > 0
  assert resume_seconds < resumed.train_seconds <= seconds_at_kill + resume_seconds
  for mine, theirs in zip(params_of(resumed.state), params_of(pretrained.state)):
    np.testing.assert_array_equal(mine, theirs)
  np.testing.assert_array_equal(jax.random.key_data(resumed.state.rng),
                                jax.random.key_data(pretrained.state.rng))
  _, _, resumed_data = checkpoints.restore(workdir)
  _, _, reference_data = checkpoints.restore(pretrained.workdir)
  assert resumed_data == reference_data
  # The killed and the resumed run reused the uninterrupted run's compiled dispatch.
  assert compiled._cache_size() == variants


class SigtermAtStep(KillAtStep):
  """A writer that sends this process SIGTERM when asked to log `step`."""

  def write(self, step, metrics):
    del metrics
    if step == self.step:
      os.kill(os.getpid(), signal.SIGTERM)


def test_sigterm_stops_with_an_interim_checkpoint_and_loses_no_step(tmp_path, pretrained):
  workdir = str(tmp_path)
  handler = signal.getsignal(signal.SIGTERM)
  # Signalled while step 2 is logged: the next dispatch ends at step 3, off the cadence of 2.
  with pytest.raises(checkpoint_writer.Terminated, match="stopped by SIGTERM at step 3 of 6"):
    train.train(experiment_config(), workdir, data=make_data(), phase="pretrain",
                writer=SigtermAtStep(2), progress=False)
  assert signal.getsignal(signal.SIGTERM) == handler
  assert checkpoints.all_steps(workdir) == [2, 3] and checkpoints.interim_steps(workdir) == [3]
  resumed = train.train(experiment_config(), workdir, data=make_data(), phase="pretrain",
                        progress=False)
  for mine, theirs in zip(params_of(resumed.state), params_of(pretrained.state)):
    np.testing.assert_array_equal(mine, theirs)
  # The interim step went once step 4 was written: selection sees the cadence's steps only.
  assert checkpoints.all_steps(workdir) == [2, 4, 6] and checkpoints.interim_steps(workdir) == []


def test_device_rows_gather_the_host_mixers_batches_with_exact_prior_rows():
  # The device path draws its rows from the same generators as the host path's BatchMixer, so
  # the batch gathered on the device is the host's batch, with exactly floor(B * tau) prior rows.
  schedule = MixingSchedule(tau=0.7)  # floor(8 * 0.7) = 5
  host, device = make_data(), make_data()
  rows, offsets = dispatch.build_device_rows(device.prior.dataset, device.target.dataset, None)
  assert rows.images.shape[0] == 64  # 28 + 14 rows, padded to a power of two
  host_mixer = BatchMixer(host.prior, host.target, schedule, BATCH_SIZE, host.vocab)
  device_mixer = BatchMixer(device.prior, device.target, schedule, BATCH_SIZE, device.vocab)
  for _ in range(3):
    batch, host_metrics = host_mixer.next()
    drawn, device_metrics = device_mixer.next_rows()
    assert [len(drawn["prior"]), len(drawn["target"])] == [5, 3]
    indices = np.concatenate([drawn[name] + offsets[name] for name in ("prior", "target")])
    gathered = jax.device_get(dispatch.gather(rows, indices.astype(np.int32), host.vocab.size))
    for field, value in batch._asdict().items():
      np.testing.assert_array_equal(getattr(gathered, field), value, err_msg=field)
    assert device_metrics == host_metrics
  assert device_mixer.get_state() == host_mixer.get_state()


def test_updates_per_dispatch_and_placement_leave_the_parameters_unchanged(tmp_path, pretrained):
  # The pretrained fixture ran one update per dispatch on device-resident data.
  config = experiment_config()
  config.pretrain.updates_per_dispatch = 2
  scanned = train.train(config, str(tmp_path / "k2"), data=make_data(), phase="pretrain",
                        progress=False)
  config = experiment_config()
  config.data = ml_collections.ConfigDict(dict(placement="host"))
  on_host = train.train(config, str(tmp_path / "host"), data=make_data(), phase="pretrain",
                        progress=False)
  for result in (scanned, on_host):
    for mine, theirs in zip(params_of(result.state), params_of(pretrained.state)):
      np.testing.assert_allclose(mine, theirs, rtol=1e-5, atol=1e-6)
  assert checkpoints.all_steps(scanned.workdir) == [2, 4, 6]
  _, _, scanned_data = checkpoints.restore(scanned.workdir)
  _, _, reference_data = checkpoints.restore(pretrained.workdir)
  assert scanned_data == reference_data  # the same sampler positions: resumes the same way


def test_bad_dispatch_and_placement_settings_are_refused_before_training(tmp_path, monkeypatch):
  config = experiment_config()
  config.pretrain.updates_per_dispatch = 4  # does not divide log_every = 2
  with pytest.raises(ValueError, match=r"updates_per_dispatch=4 must be >= 1 and divide "
                                       r"config\.pretrain\.log_every=2"):
    train.train(config, str(tmp_path / "a"), data=make_data(), phase="pretrain", progress=False)
  config = experiment_config()
  config.pretrain.seed_batching = "loop"
  with pytest.raises(ValueError, match=r"seed_batching='loop' is not one of \('vmap', 'unroll'\)"):
    train.train(config, str(tmp_path / "s"), data=make_data(), phase="pretrain", progress=False)
  config = experiment_config()
  config.data = ml_collections.ConfigDict(dict(placement="gpu"))
  with pytest.raises(ValueError, match=r"data\.placement must be one of \('device', 'host'\)"):
    train.train(config, str(tmp_path / "b"), data=make_data(), phase="pretrain", progress=False)
  data = make_data()
  data = dataclasses.replace(data, prior=PoisonedSampler(data.prior, from_draw=100))
  config.data.placement = "device"
  with pytest.raises(ValueError, match="needs in-memory data.*PoisonedSampler.*placement=host"):
    train.train(config, str(tmp_path / "c"), data=data, phase="pretrain", progress=False)
  monkeypatch.setattr(dispatch, "device_memory_limit", lambda: 40_000)  # bytes
  with pytest.raises(ValueError, match=r"data take 0\.0 GiB per device, more than 60% .*"
                                       r"placement=host"):
    train.train(config, str(tmp_path / "d"), data=make_data(), phase="pretrain", progress=False)
  assert not os.path.exists(tmp_path / "d" / "checkpoints")


def test_a_failed_checkpoint_write_stops_the_run(tmp_path, monkeypatch, pretrained):
  # Writes run in the background; the one that fails raises in the loop, not silently.
  saved = checkpoints.save

  def fail_at_step_4(workdir, state, *, step, **kwargs):
    if step == 4:
      raise OSError(28, "No space left on device")
    return saved(workdir, state, step=step, **kwargs)

  monkeypatch.setattr(checkpoints, "save", fail_at_step_4)
  with pytest.raises(OSError, match="No space left"):
    train.train(experiment_config(), str(tmp_path), data=make_data(), phase="pretrain",
                progress=False)
  assert checkpoints.all_steps(tmp_path) == [2]


def test_metrics_are_prefixed_and_written_as_jsonl_and_tensorboard(pretrained):
  records = metrics_writer.read_jsonl(os.path.join(pretrained.workdir, metrics_writer.JSONL_FILE))
  assert [record["step"] for record in records] == [2, 4, 6]
  for key in ("train/critic_loss", "train/actor_loss", "train/q_data", "data/tau",
              "data/prior_count", "timer/steps_per_second", "timer/data_fraction"):
    assert key in records[-1], key
  assert records[-1]["data/prior_count"] == BATCH_SIZE
  if metrics_writer.tensorboard_available():
    events = os.listdir(os.path.join(pretrained.workdir, "tensorboard"))
    assert len(events) == 1 and events[0].startswith("events.out.tfevents.")
  assert checkpoints.all_steps(pretrained.workdir) == [2, 4, 6]


def test_without_tensorboardx_the_writer_logs_jsonl_and_says_so_once(tmp_path, monkeypatch,
                                                                     caplog):
  """The GPU machines have no tensorboardX: training must log without it."""
  find_spec = metrics_writer.importlib.util.find_spec
  monkeypatch.setattr(metrics_writer.importlib.util, "find_spec",
                      lambda name: None if name == "tensorboardX" else find_spec(name))
  metrics_writer.tensorboard_available.cache_clear()
  try:
    with caplog.at_level(logging.INFO):
      for run in ("a", "b"):
        writer = metrics_writer.make_writer(str(tmp_path / run))
        writer.write(1, {"train/critic_loss": 1.0})
        writer.close()
  finally:
    metrics_writer.tensorboard_available.cache_clear()
  assert sorted(os.listdir(tmp_path / "a")) == [metrics_writer.JSONL_FILE]
  assert metrics_writer.read_jsonl(str(tmp_path / "b" / metrics_writer.JSONL_FILE))[0]["step"] == 1
  assert [r.getMessage() for r in caplog.records].count(
      "TensorBoard events skipped: tensorboardX is not installed (pip install tensorboardX); "
      f"metrics go to {metrics_writer.JSONL_FILE} only") == 1


def test_finetuning_continues_the_pretrained_state(tmp_path, pretrained):
  workdir = str(tmp_path)
  writer = metrics_writer.make_writer(workdir, tensorboard=False)
  result = train.train(experiment_config(), workdir, data=make_data(), phase="finetune",
                       writer=writer, init_workdir=pretrained.workdir, progress=False)
  writer.close()
  assert result.step == 8 and int(result.state.step) == 8
  # Adam's step count continued from pre-training: the optimiser state was carried over.
  counts = [int(leaf) for path, leaf in jax.tree_util.tree_leaves_with_path(
      result.state.opt_states) if "count" in jax.tree_util.keystr(path)]
  assert counts and all(count == 8 for count in counts)
  records = metrics_writer.read_jsonl(os.path.join(workdir, metrics_writer.JSONL_FILE))
  assert records[-1]["data/prior_count"] == BATCH_SIZE // 2
  assert records[-1][f"data/task_count/{TARGET_TASK.replace('_', ' ')}"] > 0
  metadata = checkpoints.restore_metadata(workdir)
  assert metadata["phase"] == "finetune" and metadata["init"]["step"] == 6


def test_finetuning_refuses_an_incompatible_config_or_vocabulary(tmp_path, pretrained):
  config = experiment_config()
  config.agent.critic.hidden_dims = (32, 16)
  with pytest.raises(ValueError, match=r"agent config mismatch.*agent\.critic\.hidden_dims"):
    train.train(config, str(tmp_path / "a"), data=make_data(), phase="finetune",
                init_workdir=pretrained.workdir, progress=False)
  # A prior without one of its tasks: the one-hot still has 3 slots, but the ids moved.
  prior, target = datasets()
  other_prior = dataclasses.replace(prior, task_ids=np.zeros_like(prior.task_ids))
  vocab = joint_vocabulary(dataset_tasks(other_prior), dataset_tasks(target),
                           num_placeholders=2)
  data = TrainData.from_datasets(other_prior, target, seed=0, vocab=vocab)
  with pytest.raises(ValueError, match="task vocabulary mismatch at id 1"):
    train.train(experiment_config(), str(tmp_path / "b"), data=data, phase="finetune",
                init_workdir=pretrained.workdir, progress=False)
  with pytest.raises(ValueError, match="holds a 'pretrain' run"):
    train.train(experiment_config(), pretrained.workdir, data=make_data(), phase="finetune",
                init_workdir=pretrained.workdir, progress=False)


class PoisonedSampler:
  """Delegates to a sampler, with NaN rewards from draw number `from_draw` (1-based) on."""

  def __init__(self, sampler, from_draw: int):
    self.sampler, self.from_draw, self.draws = sampler, from_draw, 0

  def sample(self, count):
    self.draws += 1
    batch = self.sampler.sample(count)
    if self.draws >= self.from_draw:
      batch = batch._replace(rewards=np.full_like(batch.rewards, np.nan))
    return batch

  def get_state(self):
    return self.sampler.get_state()

  def set_state(self, state):
    self.sampler.set_state(state)


def test_nan_stops_training_and_keeps_the_last_good_checkpoint(tmp_path):
  """NaN rewards from step 5 on, mid-run: two checkpoints and a log step after the start, and
  between two checkpoint steps, so the NaN is caught at step 6 before it could be saved."""
  data = make_data()
  data = dataclasses.replace(data, prior=PoisonedSampler(data.prior, from_draw=5))
  with pytest.raises(train.NonFiniteMetricsError,
                     match=r"train/bellman_loss became non-finite .* at step 5.*train/critic_loss"
                           r".*last good checkpoint is step 4"):
    train.train(experiment_config(), str(tmp_path), data=data, phase="pretrain", progress=False)
  assert checkpoints.all_steps(tmp_path) == [2, 4] and checkpoints.latest_step(tmp_path) == 4
  state, metadata, _ = checkpoints.restore(tmp_path)
  assert metadata["step"] == int(state.step) == 4
  assert all(np.isfinite(leaf).all() for leaf in jax.tree.leaves(jax.device_get(state.params)))


def test_resume_refuses_other_data(tmp_path, pretrained):
  prior, target = datasets()
  shorter = prior.episodes_subset([0, 1, 2])
  vocab = joint_vocabulary(dataset_tasks(prior), dataset_tasks(target),
                           num_placeholders=1)
  data = TrainData.from_datasets(shorter, target, seed=0, vocab=vocab)
  config = experiment_config(pretrain_steps=8)  # a longer run may resume: num_steps may change
  with pytest.raises(ValueError, match="dataset_fingerprint mismatch .*prior data"):
    train.train(config, pretrained.workdir, data=data, phase="pretrain", progress=False)
  config.pretrain.batch_size = 4
  with pytest.raises(ValueError, match=r"config mismatch .*pretrain\.batch_size: 4 here, 8"):
    train.train(config, pretrained.workdir, data=make_data(), phase="pretrain", progress=False)


def test_in_memory_path_imports_no_tensorflow():
  code = "\n".join([
      "import sys",
      "sys.modules['tensorflow'] = None  # any import of TensorFlow now fails",
      "from ptr_jax import (checkpoints, device_data, evaluation, host_shares, metrics_writer,",
      "                     report, report_plots, reproduce, resume, selection,",
      "                     selection_measures, selection_plots, train, training_data, workdirs)",
      "from ptr_jax.data.mixing import BatchMixer, MixingSchedule",
      "from tests.test_train import make_data",
      "data = make_data()",
      "batch, metrics = BatchMixer(data.prior, data.target, MixingSchedule(0.5), 8,",
      "                            data.vocab).next()",
      "assert batch.images.shape == (8, 16, 16, 3) and metrics['data/prior_count'] == 4",
  ])
  env = {**os.environ, "PYTHONPATH": REPO_ROOT, "JAX_PLATFORMS": "cpu"}
  result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, env=env, capture_output=True,
                          text=True, timeout=120)
  assert result.returncode == 0, result.stderr[-3000:]


def test_experiment_configs_switch_methods_and_set_the_paper_hyperparameters():
  from experiments.configs import methods, ptr_bridge, ptr_sim
  for method in methods.METHODS:
    for module in (ptr_sim, ptr_bridge):
      full, smoke = module.get_config(method), module.get_config(f"{method},smoke")
      assert full.method == smoke.method == method
      assert smoke.pretrain.num_steps <= 32 and smoke.pretrain.batch_size <= 8
      alpha, discount, image_size = (1.0, 0.98, 128) if module is ptr_sim else (10.0, 0.96, 128)
      assert full.data.image_size == image_size
      if module is ptr_sim:  # the CPU scales train on 64 x 64 frames
        assert smoke.data.image_size == 64
        # At 128 x 128 seeds trained together run 2.4x faster written out than vmapped.
        assert full.pretrain.seed_batching == full.finetune.seed_batching == "unroll"
      if full.agent.kind == "cql" or method == "awbc":  # AW-BC's frozen critic is PTR's
        critic_agent = full.agent if full.agent.kind == "cql" else full.agent.awbc.agent
        assert (critic_agent.cql.alpha, critic_agent.discount) == (alpha, discount)
  sim = {method: ptr_sim.get_config(method) for method in methods.METHODS}
  assert sim["ptr"].finetune.enabled and sim["ptr"].pretrain.tau == 1.0
  assert sim["cql_joint"].agent.kind == "cql" and sim["cql_joint"].pretrain.tau == 0.9
  assert not sim["cql_joint"].finetune.enabled
  assert sim["bc_target_only"].pretrain.tau == 0.0 and sim["bc_target_only"].data.prior_path is None
  assert sim["bc_finetune"].agent.policy.kind == "deterministic"
  assert sim["bc_finetune"].agent.policy.dropout_rate == 0.4
  assert sim["ar_bc"].agent.policy.kind == "autoregressive"
  assert sim["awbc"].agent.awbc.enabled and sim["awbc"].awbc_workdir is None
  assert ptr_sim.get_config("ptr,pick_place").data.target_path.endswith(
      "ptr_sim_v4_pick_place_target.npz")
  from envs import suites
  for name, (prior, target) in ptr_sim.SUITE_DATASETS.items():  # the suites' own dataset names
    suite = suites.get_suite(name)
    assert (suite.prior.name, suite.target.name) == (prior, target)
  assert set(ptr_sim.SUITE_DATASETS) == set(suites.SUITES)
  variant = ptr_sim.get_config("table,bin_sort_100")
  assert variant.suite == "bin_sort_100" and not variant.paper
  assert variant.runs.ptr.data.target_path.endswith("ptr_sim_v4_bin_sort_100_target.npz")
  assert ptr_bridge.get_config("ptr").data.prior_path is None  # a required placeholder
  with pytest.raises(ValueError, match="expected one method"):
    ptr_sim.get_config("ptr,bc_joint")


def sim_experiment_config(tmp_path):
  """A smoke PTR config on toy data whose target demos carry the bin-sort instruction (so the
  simulator can evaluate the policy), 4 steps per phase."""
  import envs
  from experiments.configs import ptr_sim
  bin_sort = envs.suites.get_suite("bin_sort").target_tasks[0]
  prior = episodes(PRIOR_TASKS * 2, 0)
  target = episodes([TARGET_TASK] * 2, 10, instruction=bin_sort)
  heldout = episodes([TARGET_TASK] * 2, 20, length=9, instruction=bin_sort)
  config = ptr_sim.get_config("ptr,bin_sort,smoke")
  config.agent = tiny_cql_config()  # the update the other tests compiled
  for role, role_episodes in (("prior", prior), ("target", target), ("heldout", heldout)):
    path = str(tmp_path / f"{role}.npz")
    if not os.path.exists(path):
      envs.save_episodes(path, role_episodes)
    config.data[f"{role}_path"] = path
  config.data.image_size = IMAGE_SIZE
  for phase_config in (config.pretrain, config.finetune):
    phase_config.update(num_steps=4, log_every=2, checkpoint_every=2, batch_size=BATCH_SIZE)
  return config, bin_sort


def test_action_bounds_come_from_the_data_config_and_reach_the_checkpoint(tmp_path):
  config, _ = sim_experiment_config(tmp_path)
  default_target = training_data.load_datasets(config.data)[1]
  wide = ((-0.1, -0.1, -0.1, -0.5, -0.5, -0.5, 0.0), (0.1, 0.1, 0.1, 0.5, 0.5, 0.5, 1.0))
  config.data.action_low, config.data.action_high = wide
  data, _ = training_data.experiment_data(config)
  assert (data.transitions.action_bounds.low, data.transitions.action_bounds.high) == wide
  wide_target = training_data.load_datasets(config.data)[1]
  # Twice as wide, symmetric bounds halve the normalised deltas; the gripper's are unchanged.
  np.testing.assert_allclose(wide_target.actions[:, :6], default_target.actions[:, :6] / 2,
                             atol=1e-6)
  np.testing.assert_array_equal(wide_target.actions[:, 6], default_target.actions[:, 6])
  config.pretrain.num_steps = 2
  workdir = str(tmp_path / "wide")
  train.run(config, workdir, "pretrain", progress=False)
  policy = load_policy(workdirs.phase_workdir(workdir, "pretrain"))
  assert (policy.action_bounds.low, policy.action_bounds.high) == wide


def test_missing_data_is_named_with_how_to_make_it(tmp_path):
  config, _ = sim_experiment_config(tmp_path)
  config.data.target_path = str(tmp_path / "nowhere.npz")
  with pytest.raises(FileNotFoundError, match=r"nowhere\.npz' does not exist: `python -m "
                     r"launch\.generate_data`.*--config\.data_dir"):
    training_data.load_datasets(config.data)
  config.data.format = "rlds"
  with pytest.raises(FileNotFoundError, match="nowhere.npz' does not exist: data.prior_path"):
    training_data.load_datasets(config.data, include_prior=False)


def test_an_experiment_runs_from_its_config(tmp_path):
  """pretrain -> finetune -> select -> evaluate, as the launchers run them."""
  from ptr_jax import evaluation, selection
  config, bin_sort = sim_experiment_config(tmp_path)
  workdir = str(tmp_path / "run")
  assert train.run(config, workdir, "pretrain", progress=False).step == 4
  assert train.run(config, workdir, "finetune", progress=False).step == 8
  record = selection.run(config, workdir)
  assert record["selected_step"] in (6, 8)
  assert all(entry["action_mse"] > 0 for entry in record["checkpoints"])
  config.eval.update(num_episodes=1, max_steps=2, num_videos=1, every_checkpoint=True)
  result = evaluation.run(config, workdir)
  assert result["step"] == record["selected_step"] and result["tasks"][0]["task"] == bin_sort
  assert result["heldout_action_mse"] == record["selected_action_mse"]
  assert result["critic_prefers_demo"] == record["selected_critic_prefers_demo"]
  assert result["critic_prefers_demo_gripper"] == record["selected_critic_prefers_demo_gripper"]
  assert 0.0 <= result["critic_prefers_demo_gripper"] <= 1.0
  assert result["critic_pulls_to_demo"] == record["selected_critic_pulls_to_demo"]
  assert 0.0 <= result["critic_pulls_to_demo"] <= 1.0
  assert result["heldout_action_mse_per_dim"] == record["selected_action_mse_per_dim"]
  assert len(result["heldout_action_mse_per_dim"]) == 7
  assert 0.0 <= result["critic_prefers_demo"] <= 1.0
  assert 0.0 <= result["success_rate"] <= 1.0 and len(result["tasks"][0]["video_paths"]) == 1
  assert result["selection_vs_success"]["steps"] == [6, 8]
  # 2-step episodes cannot sort both objects: rho over all-failing checkpoints is undefined.
  assert result["selection_vs_success"]["success_rates"] == [0.0, 0.0]
  assert result["selection_vs_success"]["spearman"] is None
  for name in (metrics_writer.JSONL_FILE, selection.SELECTION_FILE, selection.PLOT_FILE,
               evaluation.EVAL_FILE):
    assert os.path.exists(os.path.join(workdir, "finetune", name)), name
  # A run without selection scores (a BC run with selection.bc_metric "last") is refused.
  with open(os.path.join(workdir, "finetune", selection.SELECTION_FILE), "w") as file:
    json.dump({"metric": None, "selected_step": 8, "selected_score": None, "checkpoints": [],
               "reason": "config.selection.bc_metric is 'last'"}, file)
  with pytest.raises(ValueError, match="has no scores .config.selection.bc_metric is 'last'.; "
                     "score the checkpoints"):
    evaluation.add_selection_vs_success(config, workdir)


def test_bc_runs_are_selected_by_heldout_action_mse_or_last(tmp_path):
  from ptr_jax import selection
  from ptr_jax.agents import bc
  config, _ = sim_experiment_config(tmp_path)
  config.agent = tiny_bc_config()
  workdir = str(tmp_path / "bc")
  train.run(config, workdir, "pretrain", progress=False)
  train.run(config, workdir, "finetune", progress=False)
  record = selection.run(config, workdir)
  assert record["metric"] == selection.METRICS["bc"]
  assert [entry["step"] for entry in record["checkpoints"]] == [6, 8]
  # Each checkpoint's score is minus its policy's action MSE on the held-out demos.
  heldout = training_data.load_datasets(config.data, include_prior=False)[2]
  phase_dir = workdirs.phase_workdir(workdir, "finetune")
  vocab = TaskVocabulary.from_dict(checkpoints.restore_metadata(phase_dir, 8)["vocab"])
  trajectories = training_data.with_vocabulary(heldout, vocab).trajectories()
  template = checkpoints.abstract_state(config.agent, vocab_size=vocab.size,
                                        image_size=IMAGE_SIZE)
  for entry in record["checkpoints"]:
    state, _, _ = checkpoints.restore(phase_dir, template, step=entry["step"])
    expected = heldout_action_mse(bc, state, trajectories, config.agent)
    assert entry["action_mse"] == pytest.approx(expected, rel=1e-5)
    assert entry["score"] == pytest.approx(-expected, rel=1e-5)
  best = max(record["checkpoints"], key=lambda entry: (entry["score"], entry["step"]))
  assert record["selected_step"] == best["step"]
  assert os.path.exists(os.path.join(phase_dir, selection.MSE_PLOT_FILE))
  config.selection.bc_metric = "last"
  assert selection.run(config, workdir)["selected_step"] == 8
  config.selection.bc_metric = "mse"
  with pytest.raises(ValueError, match="bc_metric is 'mse'; expected one of"):
    selection.run(config, workdir)
  config.selection.bc_metric = "heldout_action_mse"
  config.data.heldout_path = None
  with pytest.raises(ValueError, match="held-out target episodes.*bc_metric='last'"):
    selection.run(config, workdir)


def test_tensorboard_events_read_back_with_tensorflow(tmp_path):
  pytest.importorskip("tensorboardX")
  tf = pytest.importorskip("tensorflow")
  writer = metrics_writer.TensorBoardWriter(str(tmp_path))
  writer.write(5, {"train/critic_loss": 1.5, "timer/steps_per_second": float("nan")})
  writer.write(2**40, {"data/tau": 0.9})
  (path,) = tmp_path.iterdir()  # events.out.tfevents.<time>.<host>.<pid>
  assert path.name.startswith("events.out.tfevents.") and path.name.endswith(f".{os.getpid()}")
  assert len(list(tf.compat.v1.train.summary_iterator(str(path)))) == 4  # flushed, not closed
  writer.close()
  events = list(tf.compat.v1.train.summary_iterator(str(path)))
  assert events[0].file_version == "brain.Event:2"
  # A session START at the first logged step: TensorBoard drops an earlier file's steps from
  # there on (a resumed run logs them again).
  assert events[1].step == 5 and events[1].session_log.status == events[1].session_log.START
  scalars = [(event.step, {value.tag: value.simple_value for value in event.summary.value})
             for event in events[2:]]
  assert scalars[0][0] == 5 and scalars[0][1]["train/critic_loss"] == 1.5
  assert np.isnan(scalars[0][1]["timer/steps_per_second"])
  assert scalars[1] == (2**40, {"data/tau": pytest.approx(0.9)})


def test_table_report_aggregates_seeds_with_intervals(tmp_path):

  def record(method, seed, successes, score, task="sort both", mse=None, prefers=None,
             per_dim=None, close=None, height=None, lift=None, placed=None, gripper=None,
             pulls=None, close_step=None, approach=None, swapped=None):
    return {"method": method, "seed": seed, "success_rate": successes / 10,
            "tasks": [{"task": task, "success_rate": successes / 10, "num_episodes": 10,
                       "median_first_close_offset": close,
                       "median_first_close_height": height,
                       "median_first_close_step": close_step, "lift_rate": lift,
                       "placed_rates": placed, "swapped_rate": swapped}],
            "selection_score": score, "heldout_action_mse": mse, "critic_prefers_demo": prefers,
            "critic_prefers_demo_gripper": gripper, "critic_pulls_to_demo": pulls,
            "critic_prefers_demo_gripper_approach": approach,
            "heldout_action_mse_per_dim": per_dim,
            "wall_seconds": 60.0}
  records = [record("ptr", 0, 3, 0.5, mse=0.2, prefers=0.9, per_dim=[0.1, 0.3], close=0.02,
                    height=-0.04, lift=0.2, placed=[0.2, 0.0], gripper=0.95, pulls=0.5,
                    close_step=30, approach=0.2, swapped=0.1),
             record("ptr", 1, 5, 0.7, mse=0.4, prefers=0.7, per_dim=[0.3, 0.5], close=0.03,
                    height=-0.02, lift=0.6, placed=[0.4, 0.1], gripper=0.85, pulls=0.3,
                    close_step=41, approach=0.4, swapped=0.3),
             record("ptr", 2, 4, 0.6), record("bc_finetune", 0, 1, None)]
  rows = report.aggregate(records)
  assert [row["method"] for row in rows] == ["ptr", "bc_finetune"]
  ptr, bc = rows
  assert ptr["success_rate"] == pytest.approx(0.4) and ptr["episodes"] == 30
  # t-interval over 3 seeds: t(0.975, 2) = 4.303, sd = 0.1.
  assert ptr["ci95_half_width"] == pytest.approx(4.3027 * 0.1 / np.sqrt(3), rel=1e-3)
  low, high = ptr["pooled_wilson_95"]
  assert low < 0.4 < high and ptr["selection_score"] == pytest.approx(0.6)
  assert np.isnan(bc["ci95_half_width"]) and bc["selection_score"] is None
  # The held-out action MSE: the mean over the seeds that recorded one.
  assert ptr["heldout_action_mse"] == pytest.approx(0.3) and bc["heldout_action_mse"] is None
  assert ptr["critic_prefers_demo"] == pytest.approx(0.8) and bc["critic_prefers_demo"] is None
  assert ptr["critic_prefers_demo_gripper"] == pytest.approx(0.9)
  assert bc["critic_prefers_demo_gripper"] is None
  assert ptr["critic_prefers_demo_gripper_approach"] == pytest.approx(0.3)
  assert bc["critic_prefers_demo_gripper_approach"] is None
  assert ptr["critic_pulls_to_demo"] == pytest.approx(0.4) and bc["critic_pulls_to_demo"] is None
  assert ptr["heldout_action_mse_per_dim"] == pytest.approx([0.2, 0.4])
  assert bc["heldout_action_mse_per_dim"] is None
  # The first-close offset: the mean over the seeds whose episodes closed the gripper.
  assert ptr["first_close_offset"] == pytest.approx(0.025) and bc["first_close_offset"] is None
  assert ptr["first_close_height"] == pytest.approx(-0.03) and bc["first_close_height"] is None
  assert ptr["first_close_step"] == pytest.approx(35.5) and bc["first_close_step"] is None
  assert ptr["lift_rate"] == pytest.approx(0.4) and bc["lift_rate"] is None
  assert ptr["placed_rates"] == pytest.approx([0.3, 0.05]) and bc["placed_rates"] is None
  assert ptr["swapped_rate"] == pytest.approx(0.2) and bc["swapped_rate"] is None
  assert ptr["selected_steps"] == [None] * 3  # these records name no step
  path = report.write_report(rows, str(tmp_path), title="test table", setting="unit test",
                                paper={"ptr": (17.41, 1.77)})
  text = open(path).read()
  assert "| ptr | 3 | 40.00 +- 24.84 |" in text and "ptr 17.41 +- 1.77" in text
  # Selection score, no every-checkpoint evaluation, held-out action MSE, critic preference.
  # (the last action dimension's MSE in brackets, and the preference over the flipped gripper)
  assert ("| 0.600 | n/a | 0.300 (0.40) | 80 (90; 30) | 40 | 2.5 / -3.0 (36) | 40 | 30 / 5; 20 |"
          in text)
  assert "| n/a | n/a | n/a | n/a | n/a | n/a / n/a | n/a | n/a |" in text
  assert "values the demonstrated action above its actor's" in text and "minus their held-out action MSE" in text
  assert "The suite's target tasks" not in text  # no target tasks given
  assert "Runs (UTC dates): not in their run.json." in text  # these records carry no date
  assert "Scale: training steps not recorded; unit test. Device: unknown." in text
  assert os.path.exists(tmp_path / report_plots.CHART_FILE)
  # A method evaluated on other tasks than the suite's target is marked, and the paper's numbers
  # are left out when no row is comparable with them.
  text = open(report.write_report(rows, str(tmp_path), title="t", setting="s", paper={
      "ptr": (17.41, 1.77)}, target_tasks=["sort both"])).read()
  assert "| ptr | 3 |" in text and "ptr 17.41 +- 1.77" in text and "* " not in text
  other = report.aggregate([record("bc_zero_shot", 0, 2, None, task="red cube left")])
  assert other[0]["tasks"] == ["red cube left"]
  text = open(report.write_report(rows + other, str(tmp_path), title="t", setting="s", paper={
      "ptr": (17.41, 1.77)}, target_tasks=["sort both"])).read()
  assert "| bc_zero_shot * | 1 |" in text and "ptr 17.41 +- 1.77" in text
  assert "bc_zero_shot was evaluated on other tasks (`eval.tasks`): red cube left." in text
  text = open(report.write_report(other, str(tmp_path), title="t", setting="s", paper={
      "ptr": (17.41, 1.77)}, target_tasks=["sort both"])).read()
  assert "Paper" not in text and "The suite's target tasks: sort both." in text
  assert report_plots.plot_selection_vs_success(str(tmp_path), records) is None
  # Rows from different machines name theirs.
  mixed = report.aggregate([dict(record("ptr", 0, 3, 0.5), device="H100", date="2026-12-21"),
                               dict(record("awbc", 0, 1, None), device="H200", date="2026-12-19")])
  text = open(report.write_report(mixed, str(tmp_path), title="t", setting="s")).read()
  assert "Device: H100, H200." in text and "Devices: ptr H100; awbc H200." in text
  # The report dates the runs by their records, not by when it is written.
  assert "Runs (UTC dates): 2026-12-19 to 2026-12-21." in text
  # rho(score, success) is the mean over the seeds where it is defined, and drawn per seed.
  for run, rho in zip(records[:3], (0.5, None, 0.1)):
    run.update(step=20, selection_vs_success={
        "steps": [10, 20], "scores": [0.2, 0.4], "success_rates": [0.1, 0.3], "spearman": rho})
  assert report.aggregate(records)[0]["selection_vs_success"] == pytest.approx(0.3)
  assert report.aggregate(records)[0]["selected_steps"] == [20, 20, 20]
  plot = report_plots.plot_selection_vs_success(str(tmp_path), records)
  assert plot == str(tmp_path / report_plots.SELECTION_PLOT_FILE) and os.path.getsize(plot) > 0
  # A panel per method (their scores' scales differ), holding the seeds that were measured.
  records[3].update(step=20, selection_vs_success={
      "steps": [10, 20], "scores": [-0.3, -0.2], "success_rates": [0.0, 0.1], "spearman": 1.0})
  panels = report_plots.selection_panels(records)
  assert list(panels) == ["ptr", "bc_finetune"]
  assert [run["seed"] for run in panels["ptr"]] == [0, 1, 2]
  assert panels["bc_finetune"] == [records[3]]
  assert report_plots.plot_selection_vs_success(str(tmp_path), records) == plot
  # Learning curves: success and score by checkpoint step, over the steps every seed has.
  records[2]["selection_vs_success"] = {
      "steps": [10, 20, 30], "scores": [0.2, 0.4, 0.5], "success_rates": [0.3, 0.6, 0.9],
      "spearman": 1.0}
  curves = report_plots.learning_curves(records)
  assert list(curves) == ["ptr", "bc_finetune"]
  assert curves["ptr"]["steps"].tolist() == [10, 20]
  assert curves["ptr"]["success"].mean(axis=0) == pytest.approx([(0.1 + 0.1 + 0.3) / 3,
                                                                  (0.3 + 0.3 + 0.6) / 3])
  assert curves["bc_finetune"]["score"].tolist() == [[-0.3, -0.2]]
  assert curves["ptr"]["selected"].tolist() == [20, 20, 20]
  learning_plot = report_plots.plot_learning_curves(str(tmp_path), curves)
  assert learning_plot == str(tmp_path / report_plots.LEARNING_FILE)
  text = open(report.write_report(report.aggregate(records), str(tmp_path), title="t",
                                  learning=curves, learning_file="x.png")).read()
  assert "- ptr: 10: 17%, 20: 40%" in text and "- bc_finetune: 10: 0%, 20: 10%" in text
  assert "![learning curves](x.png)" in text
  assert report_plots.plot_learning_curves(
      str(tmp_path / "none"), report_plots.learning_curves(records[:0])) is None


def test_table_methods_and_step_counts_come_from_the_command_line():
  from experiments.configs import ptr_sim
  from ptr_jax import reproduce
  for spelling in ("ptr,bc_finetune", "(ptr,bc_finetune)", ("(ptr,bc_finetune)",),
                   ("ptr", "bc_finetune"), "('ptr', 'bc_finetune')"):
    assert reproduce.method_names(spelling) == ["ptr", "bc_finetune"], spelling
  assert reproduce.method_names(()) == []
  table = ptr_sim.get_config("table")
  table.pretrain_steps, table.finetune_steps = 6000, 3000
  ptr = table.runs.ptr.copy_and_resolve_references()
  joint = table.runs.cql_joint.copy_and_resolve_references()
  assert (ptr.pretrain.num_steps, ptr.finetune.num_steps) == (6000, 3000)
  assert ptr.finetune.checkpoint_every == 3000 // ptr_sim.FINETUNE_CHECKPOINTS
  assert joint.pretrain.num_steps == 9000 and not joint.finetune.enabled
  # A single-phase run saves as many checkpoints as fine-tuning does.
  assert joint.pretrain.checkpoint_every == 9000 // ptr_sim.FINETUNE_CHECKPOINTS
  # The step counts reach the methods at the small scales too, with the scale's cadence.
  quickstart = ptr_sim.get_config("table,quickstart")
  assert quickstart.runs.ptr.copy_and_resolve_references().finetune.num_steps == 200
  quickstart.pretrain_steps, quickstart.finetune_steps = 1200, 800
  ptr = quickstart.runs.ptr.copy_and_resolve_references()
  assert (ptr.pretrain.num_steps, ptr.finetune.num_steps) == (1200, 800)
  assert (ptr.pretrain.checkpoint_every, ptr.finetune.checkpoint_every) == (1200, 200)
  assert quickstart.runs.bc_joint.copy_and_resolve_references().pretrain.num_steps == 2000


def test_table_awbc_weights_with_the_tables_ptr_run_and_agent():
  from experiments.configs import ptr_sim
  from ptr_jax import reproduce
  table = ptr_sim.get_config("table")
  table.runs.ptr.agent.critic.share_encoder = False  # a PTR override AW-BC must follow
  awbc = reproduce.seed_config(table, "runs/t", "awbc", 2)
  assert awbc.seed == 2 and awbc.awbc_workdir == os.path.join("runs/t", "ptr", "seed_2",
                                                              "finetune")
  assert awbc.agent.awbc.agent.to_json() == table.runs.ptr.agent.to_json()
  table.runs.awbc.awbc_workdir = "elsewhere/finetune"  # a PTR run of the user's: left as given
  own = reproduce.seed_config(table, "runs/t", "awbc", 0)
  assert own.awbc_workdir == "elsewhere/finetune" and own.agent.awbc.agent.critic.share_encoder
  assert reproduce.seed_config(table, "runs/t", "ptr", 1).seed == 1


def test_report_scale_comes_from_the_steps_the_runs_recorded():
  task = {"task": "t", "success_rate": 0.0, "num_episodes": 10}
  rows = report.aggregate([{"method": "ptr", "seed": seed, "success_rate": 0.0, "tasks": [task],
                            "wall_seconds": 1.0, "train_steps": steps}
                           for seed, steps in enumerate(({"pretrain": 4000, "finetune": 2000},
                                                         {"pretrain": 6000, "finetune": 0},
                                                         None))])
  assert rows[0]["total_steps"] == [6000]
  assert report.scale_text(rows, 18000) == (
      "6000 training steps per method-seed (33% of the full 18000)")
  assert report.scale_text(rows) == "6000 training steps per method-seed"
  assert report.scale_text([{"total_steps": [18000]}], 18000) == (
      "full, 18000 training steps per method-seed")
  assert report.scale_text([{"total_steps": [6000, 18000]}], 18000) == (
      "6000 to 18000 training steps per method-seed (33% to 100% of the full 18000)")
  assert report.scale_text([{"total_steps": []}], 18000) == "training steps not recorded"


def test_report_only_aggregates_finished_runs_and_names_the_missing(tmp_path):
  from envs import suites
  from experiments.configs import ptr_sim
  from ptr_jax import reproduce
  table = ptr_sim.get_config("table")
  table.methods, table.seeds = ("ptr", "bc_finetune"), (0, 1)
  (bin_sort,) = suites.get_suite("bin_sort").target_tasks
  with pytest.raises(FileNotFoundError, match="no finished method-seed"):
    reproduce.report_table(table, str(tmp_path))
  for method, seed, successes in (("ptr", 0, 3), ("bc_finetune", 1, 1)):
    run_dir = tmp_path / method / f"seed_{seed}"
    run_dir.mkdir(parents=True)
    (run_dir / reproduce.RUN_FILE).write_text(json.dumps({
        "method": method, "seed": seed, "success_rate": successes / 50,
        "tasks": [{"task": bin_sort, "success_rate": successes / 50, "num_episodes": 50}],
        "selection_score": None, "wall_seconds": 100.0, "device": "NVIDIA H200",
        "train_steps": {"pretrain": 6000, "finetune": 3000}}))
  rows, missing = reproduce.report_table(table, str(tmp_path))
  assert [row["method"] for row in rows] == ["ptr", "bc_finetune"]
  assert missing == ["ptr/seed_1", "bc_finetune/seed_0"]
  text = (tmp_path / report.REPORT_FILE).read_text()
  assert "Device: NVIDIA H200." in text and "ptr/seed_1, bc_finetune/seed_0" in text
  assert "Devices:" not in text   # one machine for every row
  assert "Selected checkpoints (step, per seed): ptr n/a; bc_finetune n/a." in text
  assert "| ptr | 1 | 6.00 +- n/a |" in text and "| 6000 + 3000 | 1.7 min |" in text
  # The scale is the runs' step counts, whatever the config is named (its full: 12000 + 6000).
  assert "Scale: 9000 training steps per method-seed (50% of the full 18000)." in text
  assert f"The suite's target tasks: {bin_sort}." in text and "ptr 17.41" in text
  assert report_plots.CURVES_FILE not in text  # the runs logged no training metrics
  assert report_plots.SELECTION_PLOT_FILE not in text  # nor were evaluated at every checkpoint
  ptr_run = tmp_path / "ptr" / "seed_0" / reproduce.RUN_FILE
  record = json.loads(ptr_run.read_text())
  record.update(step=3000, selection_vs_success={
      "steps": [1500, 3000], "scores": [0.1, 0.3], "success_rates": [0.0, 0.06], "spearman": 1.0})
  ptr_run.write_text(json.dumps(record))
  reproduce.report_table(table, str(tmp_path))
  text = (tmp_path / report.REPORT_FILE).read_text()
  assert f"![selection vs success]({report_plots.SELECTION_PLOT_FILE})" in text
  # rho(score, success) of the one measured seed; no held-out action MSE or critic measures.
  assert "| 1.000 | n/a | n/a | n/a | n/a / n/a | n/a | n/a | 6000 + 3000 |" in text
  assert "Selected checkpoints (step, per seed): ptr 3000; bc_finetune n/a." in text
  # The launcher prints strict JSON lines: one seed's undefined interval is null, not NaN.
  result = subprocess.run(
      [sys.executable, "-m", "launch.reproduce", "--config=experiments/configs/ptr_sim.py:table",
       f"--workdir={tmp_path}", "--config.methods=ptr,bc_finetune", "--config.seeds=(0,1)",
       "--report_only"], cwd=REPO_ROOT,
      env={**os.environ, "PYTHONPATH": REPO_ROOT, "JAX_PLATFORMS": "cpu"},
      capture_output=True, text=True, timeout=300)
  assert result.returncode == 0, result.stderr[-3000:]
  lines = [json.loads(line, parse_constant=lambda constant: pytest.fail(f"{constant} printed"))
           for line in result.stdout.splitlines() if line.startswith("{")]
  assert lines[0] == {"missing": ["ptr/seed_1", "bc_finetune/seed_0"]}
  assert [line["method"] for line in lines[1:]] == ["ptr", "bc_finetune"]
  assert lines[1]["ci95_half_width"] is None and lines[1]["success_rate"] == pytest.approx(0.06)


def test_report_plots_training_curves_across_both_phases(tmp_path):
  records = []
  for method, seed, metric, phases in (("ptr", 0, "train/q_data", ("pretrain", "finetune")),
                                       ("ptr", 1, "train/q_data", ("pretrain", "finetune")),
                                       ("bc_joint", 0, "train/bc_loss", ("pretrain",))):
    run_dir = tmp_path / method / f"seed_{seed}"
    for phase, steps in zip(phases, ((10, 20), (30, 40))):
      writer = metrics_writer.JsonlWriter(str(run_dir / phase / metrics_writer.JSONL_FILE))
      for step in steps:
        writer.write(step, {metric: -step / 10 - seed, "timer/steps_per_second": 5.0})
      writer.close()
    records.append({"method": method, "seed": seed, "train_steps": {
        "pretrain": 20, "finetune": 20 if len(phases) == 2 else 0}})
  curves = report_plots.training_curves(str(tmp_path), records)
  assert set(curves) == {"train/q_data", "train/bc_loss"}
  assert set(curves["train/q_data"]) == {"ptr"} and set(curves["train/bc_loss"]) == {"bc_joint"}
  steps, values = curves["train/q_data"]["ptr"][1]  # seed 1: pre-training then fine-tuning
  np.testing.assert_array_equal(steps, [10, 20, 30, 40])
  np.testing.assert_allclose(values, [-2, -3, -4, -5])
  assert report_plots.plot_training_curves(str(tmp_path), records) == str(
      tmp_path / report_plots.CURVES_FILE)
  assert os.path.getsize(tmp_path / report_plots.CURVES_FILE) > 0
  # Runs that logged none of the curve metrics give no figure.
  assert report_plots.plot_training_curves(str(tmp_path / "empty"), records[:1]) is None


def test_report_rollouts_show_each_methods_first_seed_from_the_collected_gifs(tmp_path):
  import imageio
  # GIFs whose frame at control step t is filled with the value 10 t + seed (t capped at 15:
  # the policy stops, and the writer merges the identical frames of steps 15-20 into one):
  # which steps and seeds were read shows in the pixels.
  def record(method, seed, phase, solved_at=-1):
    videos = tmp_path / method / f"seed_{seed}" / phase / "videos"
    videos.mkdir(parents=True)
    frames = [np.full((8, 8, 3), 10 * min(t, 15) + seed, np.uint8) for t in range(21)]
    imageio.mimsave(videos / "task_000.gif", frames, duration=200, loop=0)
    # As written on another machine, whose paths do not exist here.
    device_path = f"/elsewhere/runs/{method}/{method}/seed_{seed}/{phase}/videos/task_000.gif"
    episode = {"success": solved_at >= 0, "success_step": solved_at}
    return {"method": method, "seed": seed,
            "tasks": [{"task": "t", "video_paths": [device_path], "episodes": [episode]}]}
  records = [record("ptr", 1, "finetune", solved_at=9), record("ptr", 0, "finetune", solved_at=12),
             record("bc_joint", 2, "pretrain"), {"method": "awbc", "seed": 0, "tasks": []}]
  frames, frame_of_step = report_plots.gif_steps(
      str(tmp_path / "ptr" / "seed_0" / "finetune" / "videos" / "task_000.gif"))
  assert len(frames) == 16  # merged on write
  np.testing.assert_array_equal(frame_of_step, np.minimum(np.arange(21), 15))
  rollouts = report_plots.rollout_frames(str(tmp_path), records, num_frames=5)
  assert list(rollouts) == ["ptr", "bc_joint"]  # awbc wrote no GIF
  steps, frames = rollouts["ptr"]
  np.testing.assert_array_equal(steps, [0, 5, 10, 15, 20])  # the episode's 21 steps, not 16
  assert frames.shape == (5, 8, 8, 3)
  np.testing.assert_array_equal(frames[:, 0, 0, 0], 10 * np.minimum(steps, 15))  # seed 0
  np.testing.assert_array_equal(rollouts["bc_joint"][1][:, 0, 0, 0],
                                10 * np.minimum(steps, 15) + 2)
  assert report_plots.rollout_outcome(records[1]) == "solved at step 12"
  assert report_plots.rollout_outcome(records[2]) == "failed"
  assert report_plots.rollout_outcome(records[3]) == ""
  records[2]["tasks"][0]["episodes"][0]["swapped"] = True
  assert report_plots.rollout_outcome(records[2]) == "failed: swapped"
  path = report_plots.plot_rollouts(str(tmp_path), records)
  assert path == str(tmp_path / report_plots.ROLLOUTS_FILE) and os.path.getsize(path) > 0
  assert report_plots.plot_rollouts(str(tmp_path), records[3:]) is None


def test_seed_vmapped_training_matches_separate_runs_and_resumes(tmp_path, monkeypatch,
                                                                 pretrained):
  configs = [experiment_config() for _ in range(2)]
  configs[1].seed = 1

  def together(name, phase="pretrain", writers=(None, None)):
    runs = [train.SeedRun(config, str(tmp_path / f"{name}{config.seed}"), make_data(config.seed),
                          writer, str(tmp_path / f"together{config.seed}") if phase == "finetune"
                          else None) for config, writer in zip(configs, writers)]
    return train.train_seeds(runs, phase=phase, progress=False)

  # Seed 0 alone is the module's uninterrupted run (experiment_config() on make_data(0)).
  alone = [pretrained, train.train(configs[1], str(tmp_path / "alone1"), data=make_data(1),
                                   progress=False)]
  joint = together("together")
  for one, other in zip(alone, joint):
    for mine, theirs in zip(params_of(one.state), params_of(other.state)):
      np.testing.assert_allclose(mine, theirs, rtol=1e-4, atol=1e-5)
    assert checkpoints.restore(one.workdir)[2] == checkpoints.restore(other.workdir)[2]
  assert not np.allclose(params_of(joint[0].state)[0], params_of(joint[1].state)[0])
  for config in configs:  # each seed's update written out on its own: the same parameters
    config.pretrain.seed_batching = "unroll"
  for one, other in zip(together("unrolled"), joint):
    for mine, theirs in zip(params_of(one.state), params_of(other.state)):
      np.testing.assert_allclose(mine, theirs, rtol=1e-5, atol=1e-6)
  for config in configs:
    config.pretrain.seed_batching = "vmap"

  # Killed between the seeds' writes of step 4 (seed 0's done, seed 1's not) with one checkpoint
  # kept: seed 0 still holds step 2 beside 4, and both seeds resume from 2 to the parameters of
  # the uninterrupted run.
  for config in configs:
    config.pretrain.max_to_keep = 1
  real_save = checkpoints.save

  def save_but_seed_1_at_4(**kwargs):
    if kwargs["step"] == 4 and kwargs["workdir"].endswith("cut1"):
      raise KeyboardInterrupt("killed while writing step 4")
    return real_save(**kwargs)

  monkeypatch.setattr(checkpoints, "save", save_but_seed_1_at_4)
  with pytest.raises(KeyboardInterrupt):
    together("cut")
  monkeypatch.undo()
  assert [checkpoints.all_steps(str(tmp_path / f"cut{seed}")) for seed in (0, 1)] == [[2, 4], [2]]
  for resumed, uninterrupted in zip(together("cut"), joint):
    for mine, theirs in zip(params_of(resumed.state), params_of(uninterrupted.state)):
      np.testing.assert_array_equal(mine, theirs)
    assert checkpoints.all_steps(resumed.workdir) == [resumed.step]
  for config in configs:
    config.pretrain.max_to_keep = 0

  finetuned = together("finetune", phase="finetune")
  reference = train.train(configs[1], str(tmp_path / "alone_finetune"), data=make_data(1),
                          phase="finetune", init_workdir=str(tmp_path / "together1"),
                          progress=False)
  assert finetuned[1].step == reference.step == 8
  for mine, theirs in zip(params_of(finetuned[1].state), params_of(reference.state)):
    np.testing.assert_allclose(mine, theirs, rtol=1e-4, atol=1e-5)

  other = experiment_config()
  other.seed, other.agent.optim.critic_lr = 1, 1e-3
  with pytest.raises(ValueError, match="differ in config.agent"):
    train.train_seeds([train.SeedRun(configs[0], str(tmp_path / "x0"), make_data()),
                       train.SeedRun(other, str(tmp_path / "x1"), make_data(1))])


def test_a_method_trains_its_seeds_together(tmp_path, monkeypatch):
  from ptr_jax import evaluation, reproduce
  configs = []
  for seed in (0, 1):
    config, _ = sim_experiment_config(tmp_path)
    config.seed = seed
    config.eval.update(num_episodes=1, max_steps=2, num_videos=0)
    configs.append(config)
  workdirs = [str(tmp_path / f"seed_{seed}") for seed in (0, 1)]
  records = reproduce.run_method_seeds(configs, workdirs, progress=False)
  assert [record["seed"] for record in records] == [0, 1]
  assert all(record["seeds_trained_together"] == 2 for record in records)
  assert all(record["train_steps"] == {"pretrain": 4, "finetune": 4} for record in records)
  today = datetime.datetime.now(datetime.timezone.utc).date()
  assert all(abs(datetime.date.fromisoformat(record["date"]) - today).days <= 1
             for record in records)  # the UTC date the run finished
  for workdir in workdirs:
    assert checkpoints.all_steps(os.path.join(workdir, "finetune")) == [6, 8]
  # Finished seeds are read back, not retrained; a seed finished alone later (its training
  # done, run.json lost) still records the two seeds that its checkpoints were trained with.
  os.remove(os.path.join(workdirs[1], reproduce.RUN_FILE))
  again = reproduce.run_method_seeds(configs, workdirs, progress=False)
  assert again[0] == records[0] and again[1]["seeds_trained_together"] == 2
  # Asking for every checkpoint's evaluation later adds it to the finished records; the rest
  # of each record (training steps, device, wall time, the selected checkpoint's success) stays.
  for config in configs:
    config.eval.every_checkpoint = True
  measured = reproduce.run_method_seeds(configs, workdirs, progress=False)
  for record, old in zip(measured, again):
    assert record["selection_vs_success"]["steps"] == [6, 8]
    assert {key: record[key] for key in old if key != "eval_seconds"} == {
        key: value for key, value in old.items() if key != "eval_seconds"}
  assert reproduce.run_method_seeds(configs, workdirs, progress=False) == measured
  # A call cut off during the every-checkpoint evaluation has written the seed's run.json with
  # its selected checkpoint's result; a later call adds the curve.
  os.remove(os.path.join(workdirs[1], reproduce.RUN_FILE))

  def cut_off(*args, **kwargs):
    raise KeyboardInterrupt

  monkeypatch.setattr(evaluation, "_selection_vs_success", cut_off)
  with pytest.raises(KeyboardInterrupt):
    reproduce.run_method_seeds(configs, workdirs, progress=False)
  with open(os.path.join(workdirs[1], reproduce.RUN_FILE), encoding="utf-8") as file:
    kept = json.load(file)
  assert "selection_vs_success" not in kept and kept["step"] == measured[1]["step"]
  assert kept["success_rate"] == measured[1]["success_rate"]
  monkeypatch.undo()
  again = reproduce.run_method_seeds(configs, workdirs, progress=False)
  assert again[1]["selection_vs_success"]["steps"] == [6, 8]
