"""What a data config selects (ptr_jax.data.plan), its refusals, the bounds it chooses, and
launch.inspect_data; the trainer refuses what the plan refuses, with the same message."""

import os
import subprocess
import sys

import numpy as np
import pytest

from experiments.configs import ptr_bridge
from ptr_jax.data import DataPlanError, load_index, make_plan, write_rlds_dataset
from ptr_jax.data import plan as plan_lib
from ptr_jax.types import ActionBounds
from tests.data.toy_bridge import DATASET_NAME, IMAGE_SIZE, make_episode, target_episodes

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# The toy fixture's episodes that the pnp_heldout_toykitchen6 prior filter keeps (put tasks,
# no toykitchen6 scene, the BridgeData V1 toysink3 episode 5 included) and its toykitchen6 ones.
PRIOR_IDS = [3, 4, 5, 9]
TOYKITCHEN6_IDS = [0, 1, 2, 8]


@pytest.fixture(scope="module")
def target_dir(tmp_path_factory) -> str:
  """A separate target dataset: 3 toykitchen6 demos of a new task."""
  data_dir = str(tmp_path_factory.mktemp("targets"))
  write_rlds_dataset(target_episodes(), data_dir, "targets", image_size=IMAGE_SIZE)
  return data_dir


def _config(prior: str, target: str | None = None, **data):
  config = ptr_bridge.get_config("ptr,smoke")
  config.data.update(prior_path=prior, target_path=target, stored_image_size=IMAGE_SIZE,
                     image_size=16, **data)
  return config


def _ids(selection):
  return sorted(record.episode_id for record in selection.records)


def test_plan_matches_what_the_trainer_loads(bridge_data_dir, target_dir):
  from ptr_jax import training_data
  config = _config(f"{bridge_data_dir}/{DATASET_NAME}", f"{target_dir}/targets",
                   heldout_fraction=0.34)
  plan = make_plan(config.data)
  assert not plan.problems
  assert _ids(plan.selections["prior"]) == PRIOR_IDS
  assert {record.layout for record in plan.selections["prior"].records} == {"v1", "v2"}
  assert sorted(_ids(plan.selections["target"]) + _ids(plan.selections["heldout"])) == \
      [100, 101, 102]
  assert len(plan.selections["heldout"].records) == 1
  prior, target, heldout = training_data.load_datasets(config.data)
  for role, dataset in (("prior", prior), ("target", target), ("heldout", heldout)):
    assert sorted(dataset.episode_keys) == sorted(
        record.key for record in plan.selections[role].records), role


def test_plan_text_names_each_role(bridge_data_dir, target_dir):
  config = _config(f"{bridge_data_dir}/{DATASET_NAME}", f"{target_dir}/targets",
                   heldout_fraction=0.34)
  text = make_plan(config.data).format_text()
  assert (f"prior: {bridge_data_dir}/{DATASET_NAME}, data.prior_filter: "
          "task_pattern='pnp|put|place|pick|take', exclude_scenes=('toykitchen6',)\n"
          "  selects 4 of 10 episodes, 24 of 55 steps (0 truncated)\n") in text
  prior_scenes = text.split("target: ")[0].split("scenes (")[1]
  assert "toykitchen6" not in prior_scenes, "the held-out kitchen must not be in the prior"
  assert (f"heldout: {target_dir}/targets, 0.34 of the target episodes (data.heldout_fraction, "
          "data.split_seed=0)\n  selects 1 of 3 episodes") in text
  assert (f"action normalisation: dataset (1st / 99th percentiles of {bridge_data_dir}/"
          f"{DATASET_NAME}, gripper 0..1)\n  low  [") in text
  assert text.rstrip().endswith("checks: passed (every role selects episodes; no episode is in "
                                "two roles)")


def test_filter_that_selects_nothing_is_refused_before_training(bridge_data_dir, target_dir):
  from ptr_jax import training_data
  config = _config(f"{bridge_data_dir}/{DATASET_NAME}", f"{target_dir}/targets")
  config.data.target_filter = dict(scenes=("toykitchen9",))
  with pytest.raises(DataPlanError) as error:
    plan_lib.check(config.data)
  message = str(error.value)
  assert (f"target: data.target_filter: scenes=('toykitchen9',) selects no episode of "
          f"{target_dir}/targets (3 episodes; scenes: toykitchen6; tasks: put the cup in the "
          "bowl); change the filter") in message
  with pytest.raises(DataPlanError) as trainer_error:
    training_data.load_datasets(config.data)
  assert str(trainer_error.value) == message


def test_target_that_overlaps_the_prior_is_refused(bridge_data_dir):
  from ptr_jax import training_data
  dataset = f"{bridge_data_dir}/{DATASET_NAME}"
  config = _config(dataset, dataset, heldout_fraction=0.0)  # every episode as the target
  plan = make_plan(config.data)
  assert plan.problems == [
      f"target: 4 of its 10 episodes are also prior episodes (e.g. "
      f"{plan.selections['prior'].records[0].key}); exclude them from the prior with "
      "data.prior_filter (exclude_scenes / exclude_tasks) or give the target a dataset of its own"]
  with pytest.raises(DataPlanError, match="4 of its 10 episodes are also prior episodes"):
    training_data.load_datasets(config.data)
  # Disjoint filters on one dataset are fine: the toykitchen6 demos as the target.
  config.data.target_filter = dict(scenes=("toykitchen6",))
  assert _ids(make_plan(config.data).selections["target"]) == TOYKITCHEN6_IDS
  assert not make_plan(config.data).problems


def test_heldout_overlaps_and_empty_heldout(bridge_data_dir, target_dir):
  dataset, targets = f"{bridge_data_dir}/{DATASET_NAME}", f"{target_dir}/targets"
  config = _config(dataset, targets, heldout_path=targets)
  problems = make_plan(config.data).problems
  assert len(problems) == 1 and problems[0].startswith(
      "heldout: 3 of its 3 episodes are also target episodes")
  config = _config(dataset, targets, heldout_fraction=0.2)
  config.data.target_filter = dict(tasks=("put the cup in the bowl",), min_length=6)
  assert make_plan(config.data).problems == [
      "heldout: data.heldout_fraction=0.2 of the 1 target episode(s) is none: checkpoint "
      "selection needs held-out episodes; select more target episodes, set data.heldout_path, or "
      "set data.heldout_fraction=0"]


def test_action_bounds_the_config_chooses(bridge_data_dir, tmp_path):
  dataset = f"{bridge_data_dir}/{DATASET_NAME}"
  config = _config(dataset)
  statistics = load_index(bridge_data_dir, DATASET_NAME, image_size=IMAGE_SIZE).report.statistics
  assert config.data.action_normalization == "dataset"
  bounds = plan_lib.action_bounds(config.data)
  assert bounds == statistics.dataset_bounds() and bounds != ActionBounds()
  np.testing.assert_allclose(bounds.low[:6], statistics.p01[:6])
  assert (bounds.low[6], bounds.high[6]) == (0.0, 1.0)
  config.data.action_normalization = "fixed"
  assert plan_lib.action_bounds(config.data) == ActionBounds()
  config.data.action_low = (-0.1,) * 6 + (0.0,)
  assert plan_lib.action_bounds(config.data).low == (-0.1,) * 6 + (0.0,)
  config.data.action_normalization = "dataset"
  with pytest.raises(ValueError, match=r"data.action_low / data.action_high \(\[-0.1,.*would not "
                     r"be used"):
    plan_lib.action_bounds(config.data)
  config.data.action_normalization = "percentiles"
  with pytest.raises(ValueError, match=r"action_normalization must be one of \('dataset', "
                     r"'fixed'\), got 'percentiles'"):
    plan_lib.action_bounds(config.data)
  with pytest.raises(ValueError, match="needs data.format='rlds'"):
    plan_lib.action_bounds({"format": "npz", "action_normalization": "dataset"})
  constant = [make_episode(i, "bridge_data_v2", "toykitchen1", "pick", "pick", 3)
              for i in range(2)]
  for episode in constant:
    episode.actions[:, 2] = 0.01
  write_rlds_dataset(constant, str(tmp_path), "constant", image_size=IMAGE_SIZE)
  config = _config(str(tmp_path / "constant"))
  with pytest.raises(ValueError, match=r"dataset .*constant: action\[2\] has equal 1st and 99th"):
    plan_lib.action_bounds(config.data)


def test_unknown_filter_field_is_named(bridge_data_dir):
  config = _config(f"{bridge_data_dir}/{DATASET_NAME}")
  config.data.prior_filter = dict(exclude_scene=("toykitchen6",))
  with pytest.raises(ValueError, match=r"data.prior_filter: unknown fields \['exclude_scene'\]"):
    make_plan(config.data)


def _inspect(*overrides):
  return subprocess.run(
      [sys.executable, "-m", "launch.inspect_data",
       "--config=experiments/configs/ptr_bridge.py:ptr,smoke",
       f"--config.data.stored_image_size={IMAGE_SIZE}", *overrides],
      cwd=REPO_ROOT, capture_output=True, text=True, timeout=180,
      env={**os.environ, "PYTHONPATH": REPO_ROOT})


def test_inspect_data_cli(bridge_data_dir, target_dir):
  dataset = f"{bridge_data_dir}/{DATASET_NAME}"
  result = _inspect(f"--config.data.prior_path={dataset}",
                    f"--config.data.target_path={target_dir}/targets")
  assert result.returncode == 0, result.stderr[-3000:]
  assert "selects 4 of 10 episodes, 24 of 55 steps (0 truncated)" in result.stdout
  assert "heldout: " in result.stdout and "checks: passed" in result.stdout
  overlapping = _inspect(f"--config.data.prior_path={dataset}",
                         f"--config.data.target_path={dataset}")
  assert overlapping.returncode == 1
  # 2 of the 10 episodes are held out (data.heldout_fraction 0.2): one of them is a prior one.
  assert "refused: 2 problem(s):\n  - target: 3 of its 8 episodes are also prior episodes" in \
      overlapping.stdout
  assert "\n  - heldout: 1 of its 2 episodes are also prior episodes" in overlapping.stdout
  missing = _inspect(f"--config.data.prior_path={bridge_data_dir}/nothing")
  assert missing.returncode == 1
  assert missing.stderr.strip().splitlines()[-1].endswith("does not exist: data.prior_path / "
                                                          "target_path / heldout_path name "
                                                          "bridge-layout RLDS datasets "
                                                          "'<tfds data_dir>/<name>' (docs/data.md)")
