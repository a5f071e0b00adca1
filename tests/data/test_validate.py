"""Validation catches each corruption, with the episode's file_path and step; the CLI contract."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from absl import app, flags

from tests.data.toy_bridge import DATASET_NAME, IMAGE_SIZE, make_episode
from ptr_jax.data import (DataValidationError, RldsTransitionSource, TaskVocabulary, check_episode,
                          expected_layout, load_index, write_examples, write_rlds_dataset)
from ptr_jax.data.layout import FeatureSpec
from ptr_jax.data.writer import episode_example
from ptr_jax.types import ActionBounds

SIZE = 16
REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _episode(episode_id=0, length=4):
  return make_episode(episode_id, "bridge_data_v2", "toykitchen1", "pick_cube", "pick the cube",
                      length, image_size=SIZE)


def _write_modified(tmp_path, name, edit_layout=None, edit_steps=None, length=4):
  """A one-episode dataset whose layout and/or step arrays are edited before writing."""
  layout = expected_layout(SIZE)
  example = episode_example(_episode(length=length), SIZE)
  if edit_layout:
    edit_layout(layout)
  if edit_steps:
    edit_steps(example["steps"])
  write_examples({"train": [(0, example)]}, layout, str(tmp_path), name)
  return load_index(str(tmp_path), name, image_size=SIZE, require_valid=False).report


def test_clean_dataset_has_no_problems(bridge_index):
  assert bridge_index.report.problems == []


def test_missing_key(tmp_path):
  def drop(mapping):
    mapping.pop("discount")
  report = _write_modified(tmp_path, "missing",
                           edit_layout=lambda layout: layout.pop("steps/discount"),
                           edit_steps=drop)
  assert report.problems == ["layout: missing feature steps/discount (expected tensor[] float32)"]


def test_extra_key(tmp_path):
  def add(steps):
    steps["observation"]["depth"] = np.zeros((4, 2), np.float32)
  report = _write_modified(
      tmp_path, "extra", edit_steps=add,
      edit_layout=lambda layout: layout.update(
          {"steps/observation/depth": FeatureSpec("tensor", (2,), "float32")}))
  assert report.problems == ["layout: unexpected feature steps/observation/depth "
                             "(tensor[2] float32)"]


def test_wrong_shape(tmp_path):
  def shrink(steps):
    steps["observation"]["state"] = steps["observation"]["state"][:, :6]
  report = _write_modified(
      tmp_path, "shape", edit_steps=shrink,
      edit_layout=lambda layout: layout.update(
          {"steps/observation/state": FeatureSpec("tensor", (6,), "float32")}))
  assert report.problems == ["layout: feature steps/observation/state is tensor[6] float32, "
                             "expected tensor[7] float32"]


def test_wrong_dtype(tmp_path):
  def widen(steps):
    steps["action"] = steps["action"].astype(np.float64)
  report = _write_modified(
      tmp_path, "dtype", edit_steps=widen,
      edit_layout=lambda layout: layout.update(
          {"steps/action": FeatureSpec("tensor", (7,), "float64")}))
  assert report.problems == ["layout: feature steps/action is tensor[7] float64, "
                             "expected tensor[7] float32"]


def test_wrong_image_size_gets_a_hint(tmp_path):
  write_rlds_dataset([_episode()], str(tmp_path), "small", image_size=SIZE)
  report = load_index(str(tmp_path), "small", image_size=256, require_valid=False).report
  assert len(report.problems) == 5
  assert report.problems[0].startswith("layout: feature steps/observation/image_0 is "
                                       "image[16, 16, 3] uint8, jpeg, expected image[256, 256, 3]")
  assert "--image_size=16" in report.problems[-1]


def test_oxe_bridge_layout_is_refused(tmp_path):
  """The older Open X-Embodiment 'bridge' 0.1.0: 480x640 images and a dict action."""
  layout = {
      "steps/observation/image": FeatureSpec("image", (480, 640, 3), "uint8", "jpeg"),
      "steps/observation/state": FeatureSpec("tensor", (7,), "float32"),
      "steps/observation/natural_language_instruction": FeatureSpec("text", (), "string"),
      "steps/action/world_vector": FeatureSpec("tensor", (3,), "float32"),
      "steps/action/rotation_delta": FeatureSpec("tensor", (3,), "float32"),
      "steps/action/open_gripper": FeatureSpec("tensor", (), "bool"),
      "steps/reward": FeatureSpec("tensor", (), "float32"),
      "steps/is_first": FeatureSpec("tensor", (), "bool"),
      "steps/is_last": FeatureSpec("tensor", (), "bool"),
      "steps/is_terminal": FeatureSpec("tensor", (), "bool"),
  }
  steps = {"observation": {"image": np.zeros((2, 480, 640, 3), np.uint8),
                           "state": np.zeros((2, 7), np.float32),
                           "natural_language_instruction": ["pick", "pick"]},
           "action": {"world_vector": np.zeros((2, 3), np.float32),
                      "rotation_delta": np.zeros((2, 3), np.float32),
                      "open_gripper": np.ones(2, bool)},
           "reward": np.zeros(2, np.float32), "is_first": np.array([True, False]),
           "is_last": np.array([False, True]), "is_terminal": np.array([False, True])}
  write_examples({"train": [(0, {"steps": steps})]}, layout, str(tmp_path), "bridge")
  report = load_index(str(tmp_path), "bridge", require_valid=False).report
  assert "Open X-Embodiment 'bridge' 0.1.0" in report.problems[0]
  assert "layout: missing feature steps/action (expected tensor[7] float32)" in report.problems
  assert ("layout: unexpected feature steps/action/world_vector (tensor[3] float32)"
          in report.problems)
  assert "layout: unexpected feature steps/observation/image (image[480, 640, 3] uint8, jpeg)" \
      in report.problems
  assert report.steps == 0 and report.episodes == 1


def test_empty_episode(tmp_path):
  def empty(steps):
    for key in list(steps):
      if key == "observation":
        steps[key] = {name: value[:0] for name, value in steps[key].items()}
      else:
        steps[key] = steps[key][:0]
  report = _write_modified(tmp_path, "empty", edit_steps=empty)
  file_path = _episode().file_path
  assert report.problems == [f"{file_path} (episode_id 0): empty episode (0 steps)"]


def test_one_step_episode(tmp_path):
  write_rlds_dataset([_episode(3, length=1), _episode(4, length=3)], str(tmp_path), "one",
                     image_size=SIZE)
  report = load_index(str(tmp_path), "one", image_size=SIZE, require_valid=False).report
  assert report.problems == [f"{_episode(3, 1).file_path} (episode_id 3): one-step episode "
                             "(a transition needs two observations)"]


def test_non_finite_values(tmp_path):
  episode = _episode(length=5)
  episode.states[2, 4] = np.nan
  episode.states[3, 0] = np.inf
  write_rlds_dataset([episode], str(tmp_path), "nan", image_size=SIZE)
  report = load_index(str(tmp_path), "nan", image_size=SIZE, require_valid=False).report
  assert report.problems == [f"{episode.file_path} (episode_id 0) step 2: non-finite state "
                             "(2 of 5 steps)"]


def test_large_actions_are_statistics_not_problems(tmp_path):
  """Real episodes hold rotation deltas such as -0.254 rad: data, clipped by normalisation."""
  episode = _episode(length=5)
  episode.actions[1, 0] = 0.2
  episode.actions[3, 5] = -0.254
  write_rlds_dataset([episode], str(tmp_path), "large", image_size=SIZE)
  report = load_index(str(tmp_path), "large", image_size=SIZE, require_valid=False).report
  assert report.problems == []
  statistics = report.statistics
  assert statistics.max[0] == pytest.approx(0.2) and statistics.min[5] == pytest.approx(-0.254)
  widowx = statistics.clipping_for(ActionBounds())
  assert widowx.steps == 2 and widowx.per_dim == (1, 0, 0, 0, 0, 1, 0)
  assert ("fixed (WidowX 250): 2 of 5 steps (40.0%) clipped\n"
          "    low  [-0.05, -0.05, -0.05, -0.25, -0.25, -0.25, 0]\n"
          "    high [0.05, 0.05, 0.05, 0.25, 0.25, 0.25, 1]\n") in report.format_text()


def test_check_episode_other_fields():
  steps = {"action": np.zeros((3, 7)), "state": np.zeros((3, 7)),
           "reward": np.array([0, np.nan, 0]), "discount": np.ones(3),
           "is_first": np.array([True, True, False]),
           "is_last": np.array([False, True, False]),
           "language_embedding_finite": np.array([True, True, False])}
  assert check_episode("ep", steps) == [
      "ep step 1: non-finite reward (1 of 3 steps)",
      "ep step 2: non-finite language_embedding (1 of 3 steps)",
      "ep step 1: is_first must be set exactly at step 0",
      "ep step 1: is_last must be set only at the last step 2 (or at no step, for a truncated "
      "episode)"]
  truncated = {**steps, "reward": np.zeros(3), "is_first": np.array([True, False, False]),
               "is_last": np.zeros(3, bool), "language_embedding_finite": np.ones(3, bool)}
  assert check_episode("ep", truncated) == []


def test_check_episode_shapes_and_dtypes():
  steps = {"action": np.zeros((3, 6), np.float32), "state": np.zeros((3, 7), np.int32),
           "reward": np.zeros(3), "discount": np.ones(3), "is_first": np.array([1, 0, 0], bool),
           "is_last": np.array([0, 0, 1], bool)}
  assert check_episode("ep", steps) == ["ep: action has shape (3, 6), expected (3, 7)",
                                        "ep: state has dtype int32, expected float32"]


def test_missing_camera_and_wrong_action_size_are_refused_by_the_trainer(tmp_path):
  """A feature spec that is not bridge's fails before training, naming the feature."""
  from experiments.configs import ptr_bridge
  from ptr_jax import training_data

  def no_image_3(layout):
    layout.pop("steps/observation/image_3")

  def drop_image_3(steps):
    steps["observation"].pop("image_3")

  def six_actions(layout):
    layout["steps/action"] = FeatureSpec("tensor", (6,), "float32")

  def cut_actions(steps):
    steps["action"] = steps["action"][:, :6]

  for name, edit_layout, edit_steps, problem in (
      ("nocamera", no_image_3, drop_image_3,
       "layout: missing feature steps/observation/image_3 (expected image[16, 16, 3] uint8, jpeg)"),
      ("sixdims", six_actions, cut_actions,
       "layout: feature steps/action is tensor[6] float32, expected tensor[7] float32")):
    report = _write_modified(tmp_path, name, edit_layout=edit_layout, edit_steps=edit_steps)
    assert report.problems == [problem]
    config = ptr_bridge.get_config("ptr,smoke")
    config.data.update(prior_path=str(tmp_path / name), target_path=str(tmp_path / name),
                       stored_image_size=SIZE)
    with pytest.raises(DataValidationError) as error:
      training_data.load_datasets(config.data)
    assert str(error.value) == report.format_problems()


def test_dataset_without_version_folder(tmp_path):
  os.makedirs(tmp_path / "bridge_dataset" / "downloads")
  with pytest.raises(FileNotFoundError) as error:
    load_index(str(tmp_path), "bridge_dataset")
  message = str(error.value)
  assert f"{tmp_path}/bridge_dataset/<version>/dataset_info.json" in message
  assert "holds ['downloads'], no version folder" in message
  from experiments.configs import ptr_bridge
  from ptr_jax import training_data
  config = ptr_bridge.get_config("ptr,smoke")
  config.data.update(prior_path=str(tmp_path / "bridge_dataset"))
  with pytest.raises(FileNotFoundError, match="no version folder"):
    training_data.load_datasets(config.data)
  assert os.listdir(tmp_path / "bridge_dataset") == ["downloads"], "nothing may be written"
  (tmp_path / "demos.npz").write_bytes(b"")
  with pytest.raises(FileNotFoundError, match=r"demos.npz is a file$"):
    load_index(str(tmp_path), "demos.npz")


def test_trainer_refuses_bad_data_with_the_same_message(tmp_path):
  episode = _episode(length=3)
  episode.actions[0, 2] = np.inf
  write_rlds_dataset([episode], str(tmp_path), "bad", image_size=SIZE)
  report = load_index(str(tmp_path), "bad", image_size=SIZE, require_valid=False).report
  with pytest.raises(DataValidationError) as error:
    RldsTransitionSource.from_directory(str(tmp_path), "bad",
                                        vocab=TaskVocabulary(("pick the cube",)),
                                        stored_image_size=SIZE)
  assert str(error.value) == report.format_problems()
  assert report.problems == [f"{episode.file_path} (episode_id 0) step 0: non-finite action "
                             "(1 of 3 steps)"]


def test_cli_text_output_on_clean_data(bridge_data_dir, run_validate_data):
  code, output = run_validate_data([f"--data_dir={bridge_data_dir}", f"--dataset={DATASET_NAME}",
                                      f"--image_size={IMAGE_SIZE}"])
  assert code == 0
  assert "episodes: 10 (file_path layouts: v1 1, v2 9)\n" in output and "steps: 55\n" in output
  assert ("scenes (4):    episodes     steps\n"
          "  tabletop            1         2\n"
          "  toykitchen2         3        19\n"
          "  toykitchen6         4        20\n"
          "  toysink3            2        14\n"
          "tasks (4):                    episodes     steps\n") in output
  assert '  "put the spoon in the pot"         4        24\n' in output
  assert "cameras with real images: image_0, image_1" in output
  assert "truncated episodes: none" in output
  assert "       dyaw" in output and "dataset (p1..p99, gripper 0..1)" in output
  assert output.rstrip().endswith("problems: none")


def test_cli_on_a_v1_dataset_reports_real_scenes_and_any_finite_action(tmp_path,
                                                                      run_validate_data):
  """Done-when of issue 47: BridgeData V1 paths give their scene folders, and finite actions of
  any magnitude are no problem."""
  episodes = [make_episode(0, "bridge_data_v1/berkeley", "toykitchen6_room8052", "put_corn_in_pot",
                           "put corn in pot", 4, image_size=SIZE),
              make_episode(1, "bridge_data_v1/berkeley", "toysink1", "put_pan_in_sink", "", 3,
                           image_size=SIZE)]
  episodes[0].actions[2, 3:6] = (-0.254, 0.9, -3.0)
  write_rlds_dataset(episodes, str(tmp_path), "v1", image_size=SIZE)
  code, output = run_validate_data([f"--data_dir={tmp_path}", "--dataset=v1",
                                      f"--image_size={SIZE}"])
  assert code == 0, output
  assert "(file_path layouts: v1 2)" in output
  assert "scenes (2):" in output and "  toykitchen6 " in output and "  toysink1 " in output
  assert "berkeley" not in output.split("tasks (")[0].split("scenes (")[1]
  assert "fixed (WidowX 250): 1 of 7 steps (14.3%) clipped" in output
  assert output.rstrip().endswith("problems: none")


def test_cli_action_bounds_flags_count_clipped_steps(tmp_path, run_validate_data):
  episode = _episode(length=4)
  episode.actions[1, 0] = 0.08  # outside WidowX's +-0.05 m: clipped, no problem
  write_rlds_dataset([episode], str(tmp_path), "wide", image_size=SIZE)
  argv = [f"--data_dir={tmp_path}", "--dataset=wide", f"--image_size={SIZE}"]
  code, output = run_validate_data(argv)
  assert code == 0 and "fixed (WidowX 250): 1 of 4 steps (25.0%) clipped" in output
  wide = ["--action_low=-0.1,-0.1,-0.1,-0.25,-0.25,-0.25,0",
          "--action_high=0.1,0.1,0.1,0.25,0.25,0.25,1"]
  code, output = run_validate_data(argv + wide)
  assert code == 0 and ("fixed (requested): 0 of 4 steps (0.0%) clipped\n"
                        "    low  [-0.1, -0.1, -0.1, -0.25, -0.25, -0.25, 0]\n") in output
  from launch import validate_data
  with pytest.raises(app.UsageError, match="need 7 values each, got 6 and 7"):
    validate_data.action_bounds(["0"] * 6, ["1"] * 7)
  with pytest.raises(app.UsageError, match="every high must exceed its low"):
    validate_data.action_bounds(["0"] * 7, ["0"] * 7)
  with pytest.raises(app.UsageError, match="must be numbers"):
    validate_data.action_bounds(["x"] * 7, ["1"] * 7)


def test_cli_needs_one_dataset(capsys):
  from launch import validate_data
  flags.FLAGS.unparse_flags()
  flags.FLAGS(["validate_data", "--dataset=x"])
  try:
    with pytest.raises(app.UsageError, match="give --data_dir and --dataset"):
      validate_data.main([])
  finally:
    flags.FLAGS.unparse_flags()


def test_cli_json_and_exit_status_on_bad_data(tmp_path):
  episode = _episode(length=4)
  episode.states[1, 1] = np.nan
  truncated = make_episode(2, "bridge_data_v2", "toykitchen1", "pick_cube", "pick the cube", 3,
                           image_size=SIZE, truncated=True)
  write_rlds_dataset([episode, _episode(1, length=1), truncated], str(tmp_path), "bad",
                     image_size=SIZE)
  result = subprocess.run(
      [sys.executable, "-m", "launch.validate_data", f"--data_dir={tmp_path}", "--dataset=bad",
       f"--image_size={SIZE}", "--json"], cwd=REPO_ROOT, capture_output=True, text=True,
      env={**os.environ, "PYTHONPATH": REPO_ROOT}, timeout=120)
  assert result.returncode == 1, result.stderr[-2000:]
  report = json.loads(result.stdout)
  assert {"episodes", "steps", "layouts", "scenes", "tasks", "scene_counts", "task_counts",
          "cameras", "truncated", "action_statistics", "problems"} <= set(report)
  assert (report["episodes"], report["steps"], report["truncated"]) == (3, 8, 1)
  assert report["scenes"] == ["toykitchen1"] and report["tasks"] == ["pick the cube"]
  assert report["scene_counts"] == {"toykitchen1": [3, 8]}
  assert report["cameras"] == ["image_0"]
  assert report["action_statistics"]["steps"] == 3  # the clean, truncated episode's steps
  assert report["problems"] == [
      f"{episode.file_path} (episode_id 0) step 1: non-finite state (1 of 4 steps)",
      f"{_episode(1, 1).file_path} (episode_id 1): one-step episode "
      "(a transition needs two observations)"]
