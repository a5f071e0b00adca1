"""Scripted demonstrators: success with the paper's action noise, the horizons, bridge-like
episode endings, and a grasp that forgives an error of issue 45's size."""

import numpy as np
import pytest

from envs import demonstrator, evaluation, generation, scene, suites, tasks, vector_env


def _sample_setups(count):
  """Single pick-and-place setups cycling over objects, bins and every domain (held out too)."""
  objects, domains = list(scene.OBJECTS), list(scene.DOMAINS)
  setups = []
  for k in range(count):
    obj = objects[k % len(objects)]
    distractor = objects[(k + 1 + k // len(objects)) % len(objects)]
    setups.append(tasks.TaskSetup(tasks.pick_place(obj, scene.BINS[k % 2]),
                                  domains[k % len(domains)], (distractor,)))
  return setups


def test_noisy_pick_place_demonstrations_succeed_within_40_steps():
  successes, lengths = [], []
  for k, setup in enumerate(_sample_setups(10)):
    env = vector_env.VectorEnv(setup, 1, image_size=None, threads=1)
    rng = np.random.default_rng(100 + k)
    recording = generation.record(env, tasks.sample_initial_state(setup, rng), rng,
                                  suites.PICK_PLACE_MAX_STEPS)   # the default noise, 0.1
    env.close()
    successes.append(recording.success)
    if recording.success:
      lengths.append(len(recording.actions))
  # 210 of 210 on a larger sample (docs/simulator.md); a small one must still nearly all succeed.
  assert np.mean(successes) >= 0.8, successes
  assert 20 <= np.median(lengths) <= 34, lengths
  # The EEF moves 1-2 cm per step at the demonstrator's actions.
  speeds = np.linalg.norm(np.diff(recording.states[:, :3], axis=0), axis=1)
  assert 0.012 < np.percentile(speeds, 75) < 0.022


def test_demonstration_ends_a_few_steps_after_success():
  setup = _sample_setups(1)[0]
  env = vector_env.VectorEnv(setup, 1, image_size=None, threads=1)
  rng = np.random.default_rng(7)
  state = tasks.sample_initial_state(setup, rng)
  recording = generation.record(env, state, rng, suites.PICK_PLACE_MAX_STEPS)
  assert recording.success
  # Replay the actions: the task must first be solved one or two steps before the end (the
  # solving step and 1-2 more), and the recording's sparse reward says when.
  env.reset([state])
  solved_at = None
  for t, action in enumerate(recording.actions):
    _, _, success = env.step(action[None].astype(np.float64))
    if success[0] and solved_at is None:
      solved_at = t + 1
  env.close()
  assert solved_at is not None and 2 <= len(recording.actions) - solved_at + 1 <= 3
  assert recording.rewards[solved_at - 1] == 1.0 and not recording.rewards[:solved_at - 1].any()


def test_bin_sort_demonstrations_fit_in_100_steps():
  setup = suites.get_suite("bin_sort").target.setups[0]
  env = vector_env.VectorEnv(setup, 1, image_size=None, threads=1)
  lengths = []
  for k in range(3):
    rng = np.random.default_rng(k)
    recording = generation.record(env, tasks.sample_initial_state(setup, rng), rng,
                                  suites.BIN_SORT_MAX_STEPS)
    if recording.success:
      lengths.append(len(recording.actions))
  env.close()
  assert len(lengths) >= 2 and max(lengths) <= 100


def test_the_action_noise_is_the_configured_gaussian():
  setup = _sample_setups(1)[0]
  env = vector_env.VectorEnv(setup, 1, image_size=None, threads=1)

  def actions(noise):
    rng = np.random.default_rng(3)
    state = tasks.sample_initial_state(setup, rng)
    return generation.record(env, state, rng, suites.PICK_PLACE_MAX_STEPS,
                             demonstrator.DemoConfig(noise=noise)).actions

  quiet, noisy = actions(0.0), actions(0.1)
  env.close()
  # Without noise the roll and pitch actions only correct the gripper's small tilt; the default
  # adds N(0, 0.1) in normalised units to every dimension: 5 mm on xyz, 0.025 rad on rpy.
  assert np.std(quiet[:, 3:5]) < 0.005
  assert 0.015 < np.std(noisy[:, 3:5]) < 0.035
  assert set(np.unique(quiet[:, 6])) == {0.0, 1.0}


def test_the_grasp_forgives_2_5_cm_across_the_fingers():
  # One point of benchmarks/grasp_tolerance.py: the noiseless demonstrator closes 2.5 cm beside
  # the red cube's centre, across the closing axis, and still lifts and places it.
  result = evaluation.evaluate_demonstrator(
      suite="bin_sort", task="put the red cube in the left bin", num_episodes=2, seed=0,
      progress=False, demo_config=demonstrator.DemoConfig(noise=0.0, grasp_error=(0, 0.025, 0)))
  assert np.all((result.first_close_offset > 0.02) & (result.first_close_offset < 0.03))
  assert result.lift_rate == 1.0 and result.success_rate == 1.0
  # ... while 6 cm above it the fingers close on nothing.
  high = evaluation.evaluate_demonstrator(
      suite="bin_sort", task="put the red cube in the left bin", num_episodes=1, seed=0,
      progress=False, demo_config=demonstrator.DemoConfig(noise=0.0, grasp_error=(0, 0, 0.06)))
  assert high.first_close_height[0] > 0.05 and high.lift_rate == 0.0


def test_the_grasp_tolerance_probe_varies_one_axis_at_a_time():
  # Importable beside the state probe (a test worker may import both): their flags do not clash.
  from benchmarks import grasp_tolerance
  from experiments.probes import state_bc  # noqa: F401  pylint: disable=unused-import
  grid = grasp_tolerance.error_grid(["0.01"], ["0.02", "0.03"], ["0.04"], ["0:0.02:0.01"])
  assert grid == [(0, 0, 0), (0.01, 0, 0), (0, 0.02, 0), (0, 0.03, 0), (0, 0, 0.04),
                  (0, 0.02, 0.01)]
  # The combined error's failure does not count against either of its axes.
  rows = [{"object": "a", "grasp_error_m": list(e), "success_rate": rate}
          for e, rate in zip(grid, [1.0, 1.0, 0.95, 0.5, 0.2, 0.0])]
  assert grasp_tolerance.forgiven(rows, 0.9) == {"a": {"along": 0.01, "across": 0.02, "up": 0.0}}
  with pytest.raises(ValueError, match="along:across:up"):
    grasp_tolerance.error_grid([], [], [], ["0.02:0.01"])


def test_bin_sort_evaluation_counts_each_placed_object():
  suite = suites.get_suite("bin_sort")
  result = evaluation.evaluate_demonstrator(suite=suite, task=suite.target_tasks[0],
                                            num_episodes=2, seed=0, progress=False)
  assert result.placed.shape == (2, 2)
  # An episode that succeeds has both objects placed at some step.
  assert np.all(result.placed[result.successes]) and result.successes.any()
  assert result.to_dict()["placed_rates"] == result.placed_rates
  # The demonstrator sorts the right way round: never swapped.
  assert result.swapped.shape == (2,) and result.to_dict()["swapped_rate"] == 0.0
  assert [episode["swapped"] for episode in result.episode_records()] == [False, False]
