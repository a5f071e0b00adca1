"""Scripted demonstrators: success rates on a small sample, bridge-like episode endings."""

import numpy as np

from envs import demonstrator, generation, scene, suites, tasks, vector_env


def _sample_setups(count):
  """Single pick-and-place setups cycling over objects, bins and every domain (held out too)."""
  objects, domains = list(scene.OBJECTS), list(scene.DOMAINS)
  setups = []
  for k in range(count):
    obj = objects[k % len(objects)]
    distractor = objects[(k * 3 + 1) % len(objects)]
    if distractor == obj:
      distractor = objects[(k + 5) % len(objects)]
    setups.append(tasks.TaskSetup(tasks.pick_place(obj, ("left bin", "right bin")[k % 2]),
                                  domains[k % len(domains)], (distractor,)))
  return setups


def test_pick_place_demonstrator_success_rate():
  successes, lengths, post_steps = [], [], []
  for k, setup in enumerate(_sample_setups(14)):
    env = vector_env.VectorEnv(setup, 1, image_size=None, threads=1)
    rng = np.random.default_rng(100 + k)
    recording = generation.record(env, tasks.sample_initial_state(setup, rng), rng,
                                  suites.PICK_PLACE_MAX_STEPS)
    env.close()
    successes.append(recording.success)
    if recording.success:
      lengths.append(len(recording.actions))
  # 99/100 on a larger sample (see the report); a small sample must still be nearly perfect.
  assert np.mean(successes) >= 13 / 14, successes
  assert 28 <= np.median(lengths) <= 40, lengths


def test_demonstration_ends_a_few_steps_after_success():
  setup = _sample_setups(1)[0]
  env = vector_env.VectorEnv(setup, 1, image_size=None, threads=1)
  rng = np.random.default_rng(7)
  state = tasks.sample_initial_state(setup, rng)
  recording = generation.record(env, state, rng, suites.PICK_PLACE_MAX_STEPS)
  assert recording.success
  # Replay the actions: the task must first be solved 2-4 steps before the end.
  env.reset([state])
  solved_at = None
  for t, action in enumerate(recording.actions):
    _, _, success = env.step(action[None].astype(np.float64))
    if success[0] and solved_at is None:
      solved_at = t + 1
  env.close()
  assert solved_at is not None and 2 <= len(recording.actions) - solved_at + 1 <= 4


def test_bin_sort_demonstrator_fits_in_80_steps():
  setup = suites.get_suite("bin_sort").target.setups[0]
  env = vector_env.VectorEnv(setup, 1, image_size=None, threads=1)
  done = 0
  for k in range(3):
    rng = np.random.default_rng(k)
    recording = generation.record(env, tasks.sample_initial_state(setup, rng), rng,
                                  suites.BIN_SORT_MAX_STEPS)
    done += recording.success
  env.close()
  assert done >= 2


def test_a_slower_descent_takes_more_steps_to_the_grasp():
  setup = _sample_setups(1)[0]
  env = vector_env.VectorEnv(setup, 1, image_size=None, threads=1)

  def steps_to_close(config):
    rng = np.random.default_rng(3)
    recording = generation.record(env, tasks.sample_initial_state(setup, rng), rng,
                                  suites.PICK_PLACE_MAX_STEPS, config)
    assert recording.success
    return int(np.argmax(recording.actions[:, 6] < 0.5)), recording.actions

  default_close, default_actions = steps_to_close(demonstrator.DemoConfig())
  slow_close, slow_actions = steps_to_close(demonstrator.DemoConfig(descend_speed=(0.2, 0.2)))
  env.close()
  # The same approach (the same random draws) up to the descent, which then takes longer.
  assert slow_close > default_close + 1
  approach = slice(0, default_close - 3)
  np.testing.assert_array_equal(slow_actions[approach], default_actions[approach])


def test_a_grasp_error_moves_where_the_gripper_closes_and_a_high_one_lifts_nothing():
  from envs import evaluation
  task = "put the red cube in the left bin"

  def first_grasp(error):
    result = evaluation.evaluate_demonstrator(
        suite="bin_sort", task=task, num_episodes=2, seed=0, progress=False,
        demo_config=demonstrator.DemoConfig(grasp_error=error))
    return result.first_close_offset, result.first_close_height, result.lift_rate

  offset, height, lifted = first_grasp((0.0, 0.0, 0.0))
  assert np.all(offset < 0.01) and np.all(np.abs(height) < 0.01) and lifted == 1.0
  offset, height, lifted = first_grasp((0.0, 0.0, 0.06))   # closes 6 cm above the cube
  assert np.all(offset < 0.01) and np.all(height > 0.05) and lifted == 0.0
  offset, _, _ = first_grasp((0.0, 0.02, 0.0))             # 2 cm beside it, across the fingers
  assert np.all((offset > 0.01) & (offset < 0.03))


def test_the_grasp_tolerance_probe_varies_one_axis_at_a_time():
  # Importable beside the state probe (a test worker may import both): their flags do not clash.
  from benchmarks import grasp_tolerance
  from experiments.probes import state_bc  # noqa: F401  pylint: disable=unused-import
  grid = grasp_tolerance.error_grid(["0.01"], ["0.02", "0.03"], ["0.04"])
  assert grid == [(0, 0, 0), (0.01, 0, 0), (0, 0.02, 0), (0, 0.03, 0), (0, 0, 0.04)]


def test_bin_sort_evaluation_counts_each_placed_object():
  from envs import evaluation
  suite = suites.get_suite("bin_sort")
  result = evaluation.evaluate_demonstrator(suite=suite, task=suite.target_tasks[0],
                                            num_episodes=2, seed=0, progress=False)
  assert result.placed.shape == (2, 2)
  # An episode that succeeds has both objects placed at some step.
  assert np.all(result.placed[result.successes]) and result.successes.any()
  assert result.to_dict()["placed_rates"] == result.placed_rates
