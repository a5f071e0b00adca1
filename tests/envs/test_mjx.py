"""MJX versus C MuJoCo on the same initial states: a few steps of state, and the scripted
demonstrator's outcome (kept tiny: the MJX step compiles for ~30 s on two CPU cores)."""

import numpy as np
import pytest

from envs import evaluation, tasks, vector_env

pytest.importorskip("jax")

SETUP = tasks.TaskSetup(tasks.pick_place("red cube", "left bin"), "simkitchen1")


def test_mjx_and_c_agree():
  states = evaluation.eval_initial_states(SETUP, 2, seed=0)
  actions = np.array([[0.03, 0.01, -0.02, 0, 0, 0.1, 1.0], [-0.02, 0.03, -0.02, 0, 0, -0.1, 0.0]])
  observations = {}
  for backend in ("mujoco", "mjx"):
    env = vector_env.VectorEnv(SETUP, 2, backend=backend, image_size=16)
    env.reset(states)
    for _ in range(3):
      observation, _, _ = env.step(actions)
    observations[backend] = observation
    env.close()
  c, x = observations["mujoco"], observations["mjx"]
  np.testing.assert_allclose(c.states, x.states, atol=2e-3)
  np.testing.assert_allclose(c.object_poses[..., :3], x.object_poses[..., :3], atol=2e-3)
  assert np.abs(c.images.astype(int) - x.images.astype(int)).mean() < 2.0


def test_demonstrator_parity_on_shared_initial_states():
  # Reuses the compiled MJX step of the test above (same scene, same batch size).
  results = {backend: evaluation.evaluate_demonstrator(
      suite=_single_task_suite(), task=SETUP.task.instruction, num_episodes=2, seed=0,
      backend=backend, batch_size=2) for backend in ("mujoco", "mjx")}
  # Closed-loop demonstrations succeed on both back ends (the 5-point parity check over many
  # episodes is `benchmarks/sim.py --parity_episodes`).
  np.testing.assert_array_equal(results["mujoco"].successes, [True, True])
  np.testing.assert_array_equal(results["mjx"].successes, results["mujoco"].successes)


def _single_task_suite():
  from envs import suites
  spec = suites.DatasetSpec("ptr_sim_v4_mjx_test", (SETUP,), episodes_per_setup=1)
  return suites.Suite("mjx_test", "one pick-and-place task", spec, spec)
