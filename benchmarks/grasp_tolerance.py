r"""How precise must a grasp be? The scripted demonstrator with a fixed error on every grasp.

  python -m benchmarks.grasp_tolerance                     # the red cube into the left bin
  python -m benchmarks.grasp_tolerance --task="put the blue capsule in the right bin" --up=0,0.02

A probe of the simulator, not of a method: the demonstrator (envs.demonstrator) ends each
descent onto the object at its usual grasp point plus DemoConfig.grasp_error, one axis at a time
(along the fingers' closing axis, across it, or up), and closes there. For each error the
table gives how often the object is lifted (EvalResult.lifted) and the task solved, on the
task's evaluation initial states (C back end, no rendering). The demonstrator retries a grasp
that lifted nothing with the same error, so "lifted" counts any attempt. Set against the first
close offset and height of a policy (the table report, experiments/probes/state_bc.py), it says
which of a policy's misses a grasp would survive.
"""

from __future__ import annotations

import time

from absl import app, flags

FLAGS = flags.FLAGS


def _define_flags():
  """Defined when run as a program only: tests import `error_grid` beside
  experiments.probes.state_bc, whose --suite, --task, --episodes and --json_rows would otherwise
  clash with these."""
  flags.DEFINE_string("suite", "bin_sort", "Simulation suite.")
  flags.DEFINE_string("task", "put the red cube in the left bin", "A task of the suite; a "
                      "pre-training task is evaluated in its first setup's domain.")
  flags.DEFINE_list("along", ["0.005", "0.01", "0.02", "0.03"],
                    "Errors [m] along the fingers' closing axis.")
  flags.DEFINE_list("across", ["0.005", "0.01", "0.02", "0.03"],
                    "Errors [m] across the closing axis.")
  flags.DEFINE_list("up", ["0.01", "0.02", "0.03", "0.04", "0.05"], "Errors [m] upwards.")
  flags.DEFINE_integer("episodes", 50, "Evaluation episodes per error.")
  flags.DEFINE_integer("seed", 0, "Seed of the initial states and the demonstrator's noise.")
  flags.DEFINE_string("json_rows", "", "If set, write the rows as JSON here.")


def error_grid(along, across, up) -> list[tuple[float, float, float]]:
  """No error first, then each axis's errors with the other two at zero."""
  grid = [(0.0, 0.0, 0.0)]
  grid += [(float(a), 0.0, 0.0) for a in along]
  grid += [(0.0, float(c), 0.0) for c in across]
  grid += [(0.0, 0.0, float(u)) for u in up]
  return grid


def main(argv):
  del argv
  from benchmarks.common import markdown_table, write_json
  from envs import demonstrator, evaluation

  rows = []
  for error in error_grid(FLAGS.along, FLAGS.across, FLAGS.up):
    start = time.perf_counter()
    result = evaluation.evaluate_demonstrator(
        suite=FLAGS.suite, task=FLAGS.task, num_episodes=FLAGS.episodes, seed=FLAGS.seed,
        progress=False, demo_config=demonstrator.DemoConfig(grasp_error=error))
    rows.append({"task": FLAGS.task, "grasp_error_m": list(error),
                 "lift_rate": result.lift_rate, "success_rate": result.success_rate,
                 "episodes": result.num_episodes,
                 "seconds": round(time.perf_counter() - start, 1)})
    print(rows[-1], flush=True)
  print(f"{FLAGS.task}: the demonstrator with a fixed grasp error, {FLAGS.episodes} episodes each")
  print(markdown_table(
      ["along closing axis (cm)", "across (cm)", "up (cm)", "lifted", "success"],
      [(*(f"{100 * e:g}" for e in r["grasp_error_m"]), f"{r['lift_rate']:.0%}",
        f"{r['success_rate']:.0%}") for r in rows]))
  write_json(FLAGS.json_rows, rows)


if __name__ == "__main__":
  _define_flags()
  app.run(main)
