r"""Simulator throughput: environment steps/s with rendering, and the demonstrator parity check.

  # CPU, C MuJoCo (threads over environments):
  MUJOCO_GL=egl python -m benchmarks.sim --backend=mujoco
  # GPU, MJX physics (rendering on the host with mujoco.Renderer, EGL):
  MUJOCO_GL=egl python -m benchmarks.sim --backend=mjx --batch_size=100
  # Parity of the scripted demonstrator's success between the back ends (same initial states):
  python -m benchmarks.sim --backend=mjx --parity_episodes=100
  # The scripted demonstrator's pick-and-place success in every domain (C back end):
  python -m benchmarks.sim --num_episodes=20 --demo_episodes_per_domain=60

Runs --num_episodes episodes of --steps steps of the bin-sort target task with random actions,
--batch_size environments at a time, and prints one JSON line (steps/s with and without the
first batch, which holds MJX's compile time).
"""

from __future__ import annotations

import json
import os
import platform
import time

os.environ.setdefault("MUJOCO_GL", "egl")

from absl import app, flags  # noqa: E402

FLAGS = flags.FLAGS
flags.DEFINE_enum("backend", "mujoco", ["mujoco", "mjx"], "Physics back end.")
flags.DEFINE_integer("num_episodes", 100, "Episodes to run.")
flags.DEFINE_integer("steps", 80, "Steps per episode.")
flags.DEFINE_integer("batch_size", 20, "Environments stepped together.")
flags.DEFINE_integer("image_size", 64, "Rendered image size; 0 turns rendering off.")
flags.DEFINE_integer("threads", 0, "C back end threads (0: one per core).")
flags.DEFINE_integer("parity_episodes", 0,
                     "If > 0, also run the demonstrator on this many evaluation initial states on "
                     "both back ends and report both success rates.")
flags.DEFINE_integer("demo_episodes_per_domain", 0,
                     "If > 0, also measure the scripted demonstrator's single pick-and-place "
                     "success in every domain (objects and bins cycled) with this many episodes.")
flags.DEFINE_integer("seed", 0, "Seed of the initial states and actions.")


def throughput() -> dict:
  import numpy as np

  from envs import evaluation, suites, vector_env

  suite = suites.get_suite("bin_sort")
  setup = suite.setup(suite.target_tasks[0])
  batch = min(FLAGS.batch_size, FLAGS.num_episodes)
  env = vector_env.VectorEnv(setup, batch, backend=FLAGS.backend,
                             image_size=FLAGS.image_size or None,
                             threads=FLAGS.threads or None)
  rng = np.random.default_rng(FLAGS.seed)
  states = evaluation.eval_initial_states(setup, FLAGS.num_episodes, FLAGS.seed)
  batch_seconds = []
  for start in range(0, FLAGS.num_episodes, batch):
    chunk = states[start:start + batch]
    chunk += [chunk[-1]] * (batch - len(chunk))
    begin = time.perf_counter()
    env.reset(chunk)
    for _ in range(FLAGS.steps):
      actions = rng.uniform(-1, 1, (batch, 7)) * np.array([0.05] * 3 + [0.25] * 3 + [0.5])
      actions[:, 6] += 0.5
      env.step(actions)
    batch_seconds.append(time.perf_counter() - begin)
  env.close()
  steps = batch * FLAGS.steps
  total = steps * len(batch_seconds)
  warm = batch_seconds[1:] or batch_seconds
  return {
      "backend": FLAGS.backend, "episodes": len(batch_seconds) * batch, "steps_per_episode":
      FLAGS.steps, "batch_size": batch, "image_size": FLAGS.image_size,
      "seconds": round(sum(batch_seconds), 2),
      "env_steps_per_s": round(total / sum(batch_seconds), 1),
      "env_steps_per_s_after_first_batch": round(steps * len(warm) / sum(warm), 1),
      "first_batch_seconds": round(batch_seconds[0], 2)}


def parity() -> dict:
  from envs import evaluation, suites

  suite = suites.get_suite("bin_sort")
  rates = {}
  for task in (suite.prior.setups[0].task.instruction, suite.target_tasks[0]):
    for backend in ("mujoco", "mjx"):
      result = evaluation.evaluate_demonstrator(
          suite=suite, task=task, num_episodes=FLAGS.parity_episodes, seed=FLAGS.seed,
          backend=backend, batch_size=min(FLAGS.parity_episodes, 100 if backend == "mjx" else 16))
      rates[f"{task} [{backend}]"] = result.success_rate
  return rates


def demonstrator_success_per_domain() -> dict:
  """Single pick-and-place success of the recorded demonstrations (C back end), per domain."""
  import numpy as np

  from envs import evaluation, generation, scene, suites, tasks, vector_env

  objects = list(scene.OBJECTS)
  rates = {}
  for domain in scene.DOMAINS:
    successes = []
    for k in range(FLAGS.demo_episodes_per_domain):
      obj = objects[k % len(objects)]
      distractor = objects[(k + 1 + k // len(objects)) % len(objects)]
      if distractor == obj:
        distractor = objects[(k + 2) % len(objects)]
      setup = tasks.TaskSetup(tasks.pick_place(obj, suites.BINS[(k // len(objects)) % 2]),
                              domain, (distractor,))
      env = vector_env.VectorEnv(setup, 1, image_size=None, threads=1)
      rng = generation.demo_rng(FLAGS.seed, f"demo_success_{domain}", k)
      recording = generation.record(env, tasks.sample_initial_state(setup, rng), rng,
                                    suites.PICK_PLACE_MAX_STEPS)
      env.close()
      successes.append(recording.success)
    low, high = evaluation.wilson_interval(sum(successes), len(successes))
    rates[domain] = {"success_rate": float(np.mean(successes)), "ci95": [round(low, 3),
                                                                         round(high, 3)]}
  return rates


def main(argv):
  del argv
  record = {"machine": platform.node(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime())}
  if FLAGS.backend == "mjx" or FLAGS.parity_episodes:
    import jax
    record["jax_devices"] = [str(d) for d in jax.devices()]
  record.update(throughput())
  if FLAGS.parity_episodes:
    record["demonstrator_parity"] = parity()
  if FLAGS.demo_episodes_per_domain:
    record["demonstrator_success_per_domain"] = demonstrator_success_per_domain()
  print(json.dumps(record))


if __name__ == "__main__":
  app.run(main)
