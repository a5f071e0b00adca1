"""Faults and bad input (issue 50): phases that know their state, damaged checkpoints, locked
workdirs, held-out data that is training data, metrics rows after a resume, and launchers that
end every refusal with exit status 1 and one clear last line. The tiny CQL agent of test_train,
compiled once."""

import dataclasses
import json
import logging
import os
import shutil
import socket
import subprocess
import sys

import numpy as np
import pytest
from absl import app

from launch import common
from ptr_jax import checkpoints, metrics_writer, selection, train, training_data, workdir_lock
from tests.conftest import truncate_arrays
from tests.test_train import (REPO_ROOT, TARGET_TASK, episodes, experiment_config, make_data,
                              params_of, sim_experiment_config)


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
  """A finished 6-step pre-training run with its metrics log, as test_train's."""
  workdir = str(tmp_path_factory.mktemp("pretrain"))
  writer = metrics_writer.make_writer(workdir, tensorboard=False)
  result = train.train(experiment_config(), workdir, data=make_data(), writer=writer,
                       progress=False)
  writer.close()
  return result


def copy_run(source: str, destination) -> str:
  shutil.copytree(source, destination)
  return str(destination)


def test_finetuning_refuses_an_unfinished_pretraining_unless_given_a_step(tmp_path, pretrained):
  unfinished = copy_run(pretrained.workdir, tmp_path / "pretrain")  # as if stopped at step 4
  shutil.rmtree(os.path.join(checkpoints.checkpoint_dir(unfinished), "6"))
  config = experiment_config()
  with pytest.raises(ValueError, match=r"needs a finished pretrain run, .* its latest checkpoint "
                                       r"is step 4, its config ends it at step 6 \(config\."
                                       r"pretrain\.num_steps=6\).*--config\.finetune\.init_step=N "
                                       r"\(its checkpoints: \[2, 4\]\)"):
    train.train(config, str(tmp_path / "a"), data=make_data(), phase="finetune",
                init_workdir=unfinished, progress=False)
  config.finetune.init_step = 5
  with pytest.raises(ValueError, match=r"init_step=5: .* no checkpoint at that step; its "
                                       r"checkpoints: \[2, 4\]"):
    train.train(config, str(tmp_path / "b"), data=make_data(), phase="finetune",
                init_workdir=unfinished, progress=False)
  for refused in ("a", "b"):  # refused before any work: no state, no checkpoint
    assert not os.path.exists(tmp_path / refused / checkpoints.CHECKPOINT_SUBDIR)
  config.finetune.init_step = 2  # asked for explicitly: not the latest, and not the end
  result = train.train(config, str(tmp_path / "c"), data=make_data(), phase="finetune",
                       init_workdir=unfinished, progress=False)
  assert result.step == 4 and checkpoints.restore_metadata(result.workdir)["init"]["step"] == 2


@pytest.mark.parametrize("phase, key, value, message", [
    ("pretrain", "num_steps", 0, r"config\.pretrain\.num_steps must be >= 1, got 0 \(a phase "
                                 r"of no steps trains and saves nothing\)"),
    ("pretrain", "checkpoint_every", -2, r"config\.pretrain\.checkpoint_every must be >= 1"),
    ("pretrain", "max_to_keep", -1, r"config\.pretrain\.max_to_keep must be >= 0"),
    ("pretrain", "tau", 1.5, r"config\.pretrain\.tau must be in \[0, 1\]"),
    ("finetune", "batch_size", 1, r"config\.finetune\.batch_size=1 with tau=0\.5 gives "
                                  r"floor\(1 x 0\.5\) = 0 prior rows"),
    ("finetune", "init_step", -1, r"config\.finetune\.init_step must be a checkpoint step"),
], ids=["no_steps", "negative_interval", "negative_max_to_keep", "tau", "no_prior_rows",
        "negative_init_step"])
def test_step_counts_and_sizes_are_refused_before_any_work(tmp_path, phase, key, value,
                                                           message):
  config = experiment_config()
  config[phase][key] = value
  with pytest.raises(ValueError, match=message):
    train.train(config, str(tmp_path / "run"), data=make_data(), phase=phase,
                init_workdir=str(tmp_path / "none"), progress=False)
  assert not os.path.exists(tmp_path / "run" / checkpoints.CHECKPOINT_SUBDIR)


def test_a_damaged_latest_checkpoint_is_moved_aside_and_the_run_resumes_before_it(
    tmp_path, pretrained, caplog):
  workdir = copy_run(pretrained.workdir, tmp_path / "run")
  truncate_arrays(os.path.join(checkpoints.checkpoint_dir(workdir), "6"))
  with caplog.at_level(logging.WARNING):
    resumed = train.train(experiment_config(), workdir, data=make_data(), phase="pretrain",
                          progress=False)
  warnings = "\n".join(record.getMessage() for record in caplog.records)
  assert "checkpoint 6 in" in warnings and "is damaged: its files cannot be read" in warnings
  assert "moved it to " + os.path.join(checkpoints.checkpoint_dir(workdir), "damaged_6") in warnings
  assert "resuming from step 4, the newest intact checkpoint" in warnings
  assert "does not match the state template" not in warnings
  assert checkpoints.all_steps(workdir) == [2, 4, 6]  # step 6 trained and saved again
  for mine, theirs in zip(params_of(resumed.state), params_of(pretrained.state)):
    np.testing.assert_array_equal(mine, theirs)  # the damage cost one interval, nothing else

  # Every checkpoint damaged: nothing is moved (that would rather be a library change), and the
  # message says how to start again.
  for step in (2, 4, 6):
    truncate_arrays(os.path.join(checkpoints.checkpoint_dir(workdir), str(step)))
  with pytest.raises(checkpoints.DamagedCheckpointError,
                     match=r"checkpoint 6 .* is damaged.*No checkpoint of that run can be read "
                           r"\(steps \[2, 4, 6\]\)\. If their files are damaged, move them aside"):
    train.train(experiment_config(), workdir, data=make_data(), phase="pretrain",
                progress=False)
  assert checkpoints.all_steps(workdir) == [2, 4, 6]


class LogThenKill(metrics_writer.JsonlWriter):
  """Writes the row of `step`, then 'kills' the run before that step's checkpoint is saved."""

  def __init__(self, path: str, step: int):
    super().__init__(path)
    self.step = step

  def write(self, step, metrics):
    super().write(step, metrics)
    if step == self.step:
      raise KeyboardInterrupt(f"killed at step {step}")


def test_a_resumed_run_logs_every_step_once(tmp_path):
  workdir = str(tmp_path)
  path = os.path.join(workdir, metrics_writer.JSONL_FILE)
  writer = LogThenKill(path, step=4)
  with pytest.raises(KeyboardInterrupt):
    train.train(experiment_config(), workdir, data=make_data(), writer=writer, progress=False)
  writer.close()
  assert checkpoints.latest_step(workdir) == 2
  assert [row["step"] for row in metrics_writer.read_jsonl(path)] == [2, 4]
  writer = metrics_writer.make_writer(workdir, tensorboard=False)
  train.train(experiment_config(), workdir, data=make_data(), writer=writer, progress=False)
  writer.close()
  assert [row["step"] for row in metrics_writer.read_jsonl(path)] == [2, 4, 6]


def test_drop_rows_after_keeps_rows_up_to_the_step_and_skips_a_cut_line(tmp_path):
  path = str(tmp_path / metrics_writer.JSONL_FILE)
  writer = metrics_writer.JsonlWriter(path)
  for step in (2, 4, 6):
    writer.write(step, {"train/loss": float(step)})
  # A row cut short by a kill.  pylint: disable-next=protected-access
  writer._file.write('{"step": 8, "train/lo')
  writer._file.flush()  # pylint: disable=protected-access
  assert metrics_writer.drop_rows_after(path, 4) == 2
  writer.write(6, {"train/loss": 6.5})  # the open writer appends after the kept rows
  writer.close()
  assert [(row["step"], row["train/loss"]) for row in metrics_writer.read_jsonl(path)] == [
      (2, 2.0), (4, 4.0), (6, 6.5)]
  assert metrics_writer.drop_rows_after(path, 6) == 0
  assert metrics_writer.drop_rows_after(str(tmp_path / "absent.jsonl"), 0) == 0


def write_lock(workdir, **holder) -> str:
  path = workdir_lock.lock_path(str(workdir))
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, "w", encoding="utf-8") as file:
    json.dump({"host": socket.gethostname(), "started": "2026-12-24T09:00:00+00:00",
               "command": "python -m launch.pretrain --workdir=runs/x", **holder}, file)
  return path


def test_a_workdir_is_locked_by_the_run_that_uses_it(tmp_path, caplog):
  holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
  try:
    path = write_lock(tmp_path / "run", pid=holder.pid)
    with pytest.raises(workdir_lock.WorkdirLockedError,
                       match=rf"run is in use by another run \(pid {holder.pid} on host "
                             rf"{socket.gethostname()}, started 2026-12-24T09:00:00\+00:00: "
                             r"python -m launch\.pretrain --workdir=runs/x\)\. Wait for it"):
      train.train(experiment_config(), str(tmp_path / "run"), data=make_data(), progress=False)
    assert json.load(open(path, encoding="utf-8"))["pid"] == holder.pid  # left as it was
    assert not os.path.exists(tmp_path / "run" / checkpoints.CHECKPOINT_SUBDIR)
  finally:
    holder.kill()
    holder.wait()

  # The holder is gone: its lock is stale and taken over, with a log line.
  with caplog.at_level(logging.WARNING), workdir_lock.hold([str(tmp_path / "run")]):
    assert json.load(open(path, encoding="utf-8"))["pid"] == os.getpid()
    with workdir_lock.hold([str(tmp_path / "run")]):  # re-entrant: run_seeds, then train_seeds
      pass
    assert os.path.exists(path)
  assert not os.path.exists(path)  # released
  assert f"taking over the stale lock of pid {holder.pid}" in caplog.text

  # Another host's lock cannot be checked from here: refused, with the command that removes it.
  path = write_lock(tmp_path / "other", host="elsewhere", pid=holder.pid)
  with pytest.raises(workdir_lock.WorkdirLockedError,
                     match=rf"on another host\), delete the lock: rm {path}"):
    with workdir_lock.hold([str(tmp_path / "other")]):
      pass


def test_selection_refuses_heldout_episodes_that_are_training_episodes(tmp_path):
  config, _ = sim_experiment_config(tmp_path)
  vocab = training_data.experiment_data(config)[0].vocab
  assert len(selection.heldout_trajectories(config, vocab)) == 2  # other demos: accepted
  config.data.heldout_path = config.data.target_path  # the target demos themselves
  with pytest.raises(ValueError, match=r"2 of the 2 held-out episodes \(config\.data\."
                                       r"heldout_path='.*target\.npz'\) are also training "
                                       r"episodes of config\.data\.target_path"):
    selection.heldout_trajectories(config, vocab)


def test_heldout_episodes_are_told_apart_by_content_not_by_key(tmp_path):
  """The simulator's held-out demos (another seed) carry the keys of the training demos."""
  import envs
  config, bin_sort = sim_experiment_config(tmp_path)
  target = episodes([TARGET_TASK] * 2, 10, instruction=bin_sort)  # the training target demos
  another_demo = dataclasses.replace(target[0], states=target[0].states + 0.01)
  config.data.heldout_path = str(tmp_path / "same_keys.npz")
  envs.save_episodes(config.data.heldout_path, [another_demo, target[1]])
  _, training, heldout = training_data.load_datasets(config.data, include_prior=False)
  assert heldout.episode_keys == training.episode_keys
  with pytest.raises(ValueError, match=r"1 of the 2 held-out episodes"):
    selection.heldout_trajectories(config, training_data.experiment_data(config)[0].vocab)


def run_launcher(*args, timeout=300):
  return subprocess.run([sys.executable, "-m", *args], cwd=REPO_ROOT, capture_output=True,
                        text=True, timeout=timeout,
                        env={**os.environ, "PYTHONPATH": REPO_ROOT, "JAX_PLATFORMS": "cpu"})


def test_a_launcher_refusal_exits_1_with_one_clear_last_line(tmp_path):
  result = run_launcher("launch.pretrain", "--config=experiments/configs/ptr_sim.py:ptr,smoke",
                        f"--workdir={tmp_path}", "--config.pretrain.num_steps=0")
  assert result.returncode == common.EXIT_REFUSED, result.stderr[-3000:]
  assert result.stderr.strip().splitlines()[-1] == (
      "error: config.pretrain.num_steps must be >= 1, got 0 (a phase of no steps trains and "
      "saves nothing)")
  assert "Traceback" not in result.stderr


def test_guarded_main_exit_statuses(monkeypatch, capsys):
  def refuse(argv):
    raise checkpoints.CheckpointSpaceError("out of disk space: checkpoint 4 needs about 2.4 MiB")

  with pytest.raises(SystemExit) as exit_info:
    common.guarded(refuse)(["prog"])
  assert exit_info.value.code == common.EXIT_REFUSED
  stderr = capsys.readouterr().err
  assert stderr.splitlines() == ["error: out of disk space: checkpoint 4 needs about 2.4 MiB"]

  monkeypatch.setattr(common, "_show_traceback", lambda: True)  # --traceback
  with pytest.raises(SystemExit):
    common.guarded(refuse)(["prog"])
  stderr = capsys.readouterr().err
  assert stderr.startswith("Traceback") and stderr.splitlines()[-1].startswith("error: out of")

  def invalid_data(argv):  # a message that lists problems: the list first, the summary last
    raise ValueError("2 problem(s) in the episodes:\n  - a.npz: NaN state\n  - b.npz: no frames")

  with pytest.raises(SystemExit):
    common.guarded(invalid_data)(["prog"])
  assert capsys.readouterr().err.splitlines()[-3:] == [
      "  - a.npz: NaN state", "  - b.npz: no frames",
      "error: 2 problem(s) in the episodes (listed above)"]

  def bug(argv):
    return {}["missing"]

  with pytest.raises(SystemExit) as exit_info:
    common.guarded(bug)(["prog"])
  assert exit_info.value.code == common.EXIT_ERROR
  stderr = capsys.readouterr().err
  assert "Traceback" in stderr and stderr.splitlines()[-1] == (
      "error: unexpected KeyError (a bug? the traceback is above): 'missing'")

  def usage(argv):
    raise app.UsageError("unexpected arguments: ['x']")

  with pytest.raises(app.UsageError):  # absl prints the usage
    common.guarded(usage)(["prog", "x"])


def test_a_config_override_of_a_missing_field_exits_1_naming_the_flag(tmp_path):
  result = run_launcher("launch.pretrain", "--config=experiments/configs/ptr_sim.py:ptr,smoke",
                        f"--workdir={tmp_path}", "--config.pretrain.batch=8")
  assert result.returncode == common.EXIT_REFUSED, result.stderr[-3000:]
  assert result.stderr.strip().splitlines()[-1].startswith(
      "error: --config.pretrain.batch: the config has no field 'batch' there")
  assert "Traceback" not in result.stderr


@pytest.mark.parametrize("config", ["ptr_sim.py:ptr,smoke", "ptr_bridge.py:ptr,smoke"])
def test_the_placement_that_refusals_suggest_is_a_config_field(tmp_path, config):
  # The device-placement refusals say "set --config.data.placement=host": the flag must parse,
  # so the run gets as far as the config's own checks (a step count, or the bridge's data paths).
  result = run_launcher("launch.pretrain", f"--config=experiments/configs/{config}",
                        f"--workdir={tmp_path}", "--config.data.placement=host",
                        "--config.pretrain.num_steps=0")
  assert result.returncode == common.EXIT_REFUSED, result.stderr[-3000:]
  assert result.stderr.strip().splitlines()[-1].startswith(
      ("error: config.pretrain.num_steps must be >= 1, got 0",
       "error: config.data.prior_path is required"))
