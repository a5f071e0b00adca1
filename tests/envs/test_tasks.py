"""Success checks on hand-built states, task names, suites (no target pair in any prior scene),
initial states, Wilson intervals."""

import numpy as np
import pytest

from envs import evaluation, generation, scene, suites, tasks

PICK = tasks.TaskSetup(tasks.pick_place("red cube", "left bin"), "simkitchen1", ("green nut",))
SORT = tasks.TaskSetup(tasks.bin_sort("red cube", "blue cylinder"), "simkitchen1")


def positions(*xyz):
  return np.array(xyz, float)


def test_pick_place_success_on_hand_built_states():
  left = PICK.scene.container_center("left bin")
  right = PICK.scene.container_center("right bin")
  far = (0.3, 0.0, 0.02)
  assert tasks.task_success(PICK, positions((*left, 0.02), far))
  assert not tasks.task_success(PICK, positions((*right, 0.02), far))     # wrong bin
  assert not tasks.task_success(PICK, positions(far, (*left, 0.02)))      # the distractor is in
  assert not tasks.task_success(PICK, positions((*left, 0.2), far))       # held above the rim
  assert not tasks.task_success(PICK, positions((left[0] + 0.07, left[1], 0.02), far))  # on wall
  batch = np.stack([positions((*left, 0.02), far), positions(far, far)])
  np.testing.assert_array_equal(tasks.task_success(PICK, batch), [True, False])


def test_bin_sort_needs_both_objects_sorted():
  left = SORT.scene.container_center("left bin")
  right = SORT.scene.container_center("right bin")
  table = (0.3, 0.0, 0.02)
  assert tasks.task_success(SORT, positions((*left, 0.02), (*right, 0.02)))
  assert not tasks.task_success(SORT, positions((*left, 0.02), table))
  assert not tasks.task_success(SORT, positions((*right, 0.02), (*left, 0.02)))  # swapped
  # Each move on its own: the first stage alone, the second alone, neither, both.
  np.testing.assert_array_equal(tasks.objects_placed(SORT, np.stack([
      positions((*left, 0.02), table), positions(table, (*right, 0.02)),
      positions((*right, 0.02), (*left, 0.02)), positions((*left, 0.02), (*right, 0.02))])),
      [[True, False], [False, True], [False, False], [True, True]])
  # Swapped: both objects in each other's bins at once; one alone, or both in one bin, is not.
  np.testing.assert_array_equal(tasks.objects_swapped(SORT, np.stack([
      positions((*right, 0.02), (*left, 0.02)), positions((*right, 0.02), table),
      positions((*right, 0.02), (*right, 0.02)), positions((*left, 0.02), (*right, 0.02))])),
      [True, False, False, False])
  assert not tasks.objects_swapped(PICK, positions((*right, 0.02), table))  # one move: never


def test_instruction_round_trip_and_errors():
  for suite in suites.SUITES.values():
    for task in suite.prior_tasks + suite.target_tasks:
      assert tasks.parse_task(task).instruction == task
  assert SORT.task.instruction == ("put the red cube in the left bin and the blue cylinder in the "
                                   "right bin")
  with pytest.raises(ValueError, match="unknown object 'red mug'; allowed"):
    tasks.pick_place("red mug", "left bin")
  with pytest.raises(ValueError, match="also task objects"):
    tasks.TaskSetup(tasks.pick_place("red cube", "left bin"), "simkitchen1", ("red cube",))
  with pytest.raises(ValueError, match=r"unknown suite 'nope'; allowed: \['bin_sort'"):
    suites.get_suite("nope")
  with pytest.raises(ValueError, match="unknown task 'put the red mug in the sink' for suite"):
    suites.get_suite("bin_sort").setup("put the red mug in the sink")
  with pytest.raises(ValueError, match=r"unknown dataset size 'huge'; allowed: \['smoke'"):
    suites.get_suite("bin_sort").prior.sized_setups("huge")


def test_suites_never_overlap_and_follow_the_paper():
  for suite in suites.SUITES.values():
    prior_pairs = {(s.task.instruction, s.domain) for s in suite.prior.setups}
    target_pairs = {(s.task.instruction, s.domain) for s in suite.target.setups}
    assert not prior_pairs & target_pairs, suite.name
    assert set(suite.prior_domains) == set(scene.TRAIN_DOMAINS)
    assert len(suite.prior_domains) >= 6
  bin_sort = suites.get_suite("bin_sort")
  # As the paper's prior: >= 13 tasks of >= 250 demonstrations, single and two-object sorts.
  per_task = {}
  for setup, count in bin_sort.prior.sized_setups("full"):
    per_task[setup.task.instruction] = per_task.get(setup.task.instruction, 0) + count
  assert len(per_task) >= 13 and min(per_task.values()) >= 250
  kinds = {tasks.parse_task(task).kind for task in per_task}
  assert kinds == {"pick_place", "bin_sort"}
  assert bin_sort.target_demos_per_task == 5
  assert bin_sort.max_steps(bin_sort.target_tasks[0]) == suites.BIN_SORT_MAX_STEPS <= 100
  assert bin_sort.max_steps(bin_sort.prior_tasks[0]) == suites.PICK_PLACE_MAX_STEPS <= 40
  # Every demonstration is recorded within its own task's horizon, prior ones too.
  for job in generation.dataset_jobs(bin_sort.prior, "full")[::250]:
    assert job.max_steps == suites.horizon(job.setup.task)
    assert job.max_steps == (40 if job.setup.task.kind == "pick_place" else 100)
  variant = suites.get_suite("bin_sort_100")  # bin-sort with more target demos: same prior, task
  assert variant.prior == bin_sort.prior and variant.target_tasks == bin_sort.target_tasks
  assert variant.target_demos_per_task == 100 and variant.target.name != bin_sort.target.name
  pick_place = suites.get_suite("pick_place")
  assert pick_place.target_demos_per_task == 100
  assert set(pick_place.target_domains) <= set(scene.HELD_OUT_DOMAINS)
  few = suites.get_suite("pick_place_10")
  assert few.target_tasks == pick_place.target_tasks and few.target_demos_per_task == 10
  # Every dataset's name says which scene version it is of.
  for suite in suites.SUITES.values():
    for spec in (suite.prior, suite.target):
      assert spec.name.startswith(f"ptr_sim_v{scene.SCENE_VERSION}_")


def test_no_prior_scene_holds_the_target_pair():
  target = set(suites.TARGET_PAIR)
  (setup,) = suites.get_suite("bin_sort").target.setups
  assert set(setup.task.objects) == target
  for suite in suites.SUITES.values():
    for setup in suite.prior.setups:
      assert not target <= set(setup.scene.objects), setup
  # ... while each of the pair's objects is demonstrated alone, and no two-object sort holds
  # either (a prior whose sorts held one each calibrated above the benchmark's range).
  prior_tasks = {s.task for s in suites.get_suite("bin_sort").prior.setups}
  assert len(prior_tasks) == 13
  for obj in target:
    assert any(task.objects == (obj,) for task in prior_tasks)
  for task in prior_tasks:
    assert len(task.objects) == 1 or not target & set(task.objects), task
  # One prior serves every suite.
  assert len({suite.prior.name for suite in suites.SUITES.values()}) == 1


def test_initial_states_are_fixed_separated_and_unused_by_demos():
  first = evaluation.eval_initial_states(SORT, 20, seed=3)
  again = evaluation.eval_initial_states(SORT, 20, seed=3)
  other = evaluation.eval_initial_states(SORT, 20, seed=4)
  assert all(np.array_equal(x.object_poses, y.object_poses) for x, y in zip(first, again))
  assert not np.array_equal(first[0].object_poses, other[0].object_poses)
  demo_starts = [tasks.sample_initial_state(SORT, generation.demo_rng(3, "ptr_sim_prior", i))
                 for i in range(20)]
  for state in first:
    assert min(np.abs(state.object_poses - d.object_poses).max() for d in demo_starts) > 1e-6
    gap = np.hypot(*(state.object_poses[0, :2] - state.object_poses[1, :2]))
    assert gap > scene.OBJECTS["red cube"].radius + scene.OBJECTS["blue cylinder"].radius


def test_wilson_interval_known_values():
  low, high = evaluation.wilson_interval(8, 10)
  assert abs(low - 0.4902) < 1e-3 and abs(high - 0.9433) < 1e-3
  assert evaluation.wilson_interval(0, 10)[0] == 0.0
  assert evaluation.wilson_interval(10, 10)[1] == pytest.approx(1.0)
  with pytest.raises(ValueError):
    evaluation.wilson_interval(3, 0)
