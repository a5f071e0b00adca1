r"""Simulator throughput: environment steps/s with rendering, the demonstrator's success and
parity between the back ends, the task objects' pixel sizes and the domains' contact sheet.

  # CPU, C MuJoCo (threads over environments):
  MUJOCO_GL=egl python -m benchmarks.sim --backend=mujoco
  # GPU, MJX physics (rendering on the host with mujoco.Renderer, EGL):
  MUJOCO_GL=egl python -m benchmarks.sim --backend=mjx --batch_size=100
  # Parity of the scripted demonstrator's success between the back ends (same initial states):
  python -m benchmarks.sim --backend=mjx --parity_episodes=100
  # The noisy scripted demonstrator's pick-and-place success and length in every domain:
  python -m benchmarks.sim --num_episodes=20 --demo_episodes_per_domain=60
  # Every task object's smallest pixel size per domain (envs.camera), and the contact sheet:
  python -m benchmarks.sim --num_episodes=20 --pixel_sizes --contact_sheet=docs/sim_domains.png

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
flags.DEFINE_integer("image_size", 128,
                     "Rendered image size (the table's policies', 128); 0 turns rendering off.")
flags.DEFINE_integer("threads", 0, "C back end threads (0: one per core).")
flags.DEFINE_integer("parity_episodes", 0,
                     "If > 0, also run the demonstrator on this many evaluation initial states on "
                     "both back ends and report both success rates.")
flags.DEFINE_integer("demo_episodes_per_domain", 0,
                     "If > 0, also measure the scripted demonstrator's single pick-and-place "
                     "success in every domain (objects and bins cycled) with this many episodes.")
flags.DEFINE_float("demo_noise", 0.1, "The demonstrator's action noise for "
                   "--demo_episodes_per_domain (the data's: 0.1).")
flags.DEFINE_bool("pixel_sizes", False, "Also survey every task object's smallest pixel size "
                  "per domain at --image_size (envs.camera.pixel_size_survey).")
flags.DEFINE_string("contact_sheet", "", "If set, write the domains' contact sheet at "
                    "--image_size here (a PNG).")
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
  """Single pick-and-place success and length of the recorded demonstrations (C back end, the
  data's action noise unless --demo_noise), per domain and over all of them."""
  import numpy as np

  from envs import demonstrator, evaluation, generation, scene, suites, tasks, vector_env

  objects = list(scene.OBJECTS)
  config = demonstrator.DemoConfig(noise=FLAGS.demo_noise)
  rates, everything, lengths = {}, [], []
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
                                    suites.PICK_PLACE_MAX_STEPS, config)
      env.close()
      successes.append(recording.success)
      if recording.success:
        lengths.append(len(recording.actions))
    low, high = evaluation.wilson_interval(sum(successes), len(successes))
    rates[domain] = {"success_rate": float(np.mean(successes)), "ci95": [round(low, 3),
                                                                         round(high, 3)]}
    everything += successes
  low, high = evaluation.wilson_interval(sum(everything), len(everything))
  rates["all"] = {"success_rate": float(np.mean(everything)), "episodes": len(everything),
                  "ci95": [round(low, 3), round(high, 3)],
                  "median_length": float(np.median(lengths)), "max_length": int(max(lengths))}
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
  if FLAGS.pixel_sizes:
    from envs import camera
    survey = camera.pixel_size_survey(FLAGS.image_size)
    record["smallest_pixel_size"] = {obj: {d: round(v, 1) for d, v in per_domain.items()}
                                     for obj, per_domain in survey.items()}
  if FLAGS.contact_sheet:
    from envs import evaluation
    record["contact_sheet"] = evaluation.domain_contact_sheet(FLAGS.contact_sheet,
                                                              image_size=FLAGS.image_size)
  print(json.dumps(record))


if __name__ == "__main__":
  app.run(main)
