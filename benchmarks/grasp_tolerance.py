r"""How precise must a grasp be? The scripted demonstrator with a fixed error on every grasp, for
every task object.

  python -m benchmarks.grasp_tolerance                        # every object, the default grid
  python -m benchmarks.grasp_tolerance --objects="red cube" --across=0.02,0.03 --episodes=20
  python -m benchmarks.grasp_tolerance --along= --across= --up= --combined=0:0.02:0.015

A probe of the simulator, not of a method: the demonstrator (envs.demonstrator), without its
action noise, closes at its usual grasp point plus DemoConfig.grasp_error, one axis at a time
(along the fingers' closing axis, across it, or up), or on several at once (--combined: a
policy's close is often off on two). For each object and error the table gives
how often the object is lifted (EvalResult.lifted) and its pick-and-place into the left bin
solved, on that task's evaluation initial states (C back end, no rendering). The demonstrator
retries a grasp that lifted nothing with the same error, so "lifted" counts any attempt. The
last table gives, per object and axis, from the single-axis errors, the largest error at which
at least --forgives of the episodes still succeed: what issue 45 asks of the scene is 2.5 cm
across, 2 cm along and 1.5 cm up for every object.
"""

from __future__ import annotations

import time

from absl import app, flags

FLAGS = flags.FLAGS
AXES = ("along", "across", "up")


def _define_flags():
  """Defined when run as a program only: tests import `error_grid` beside
  experiments.probes.state_bc,
  whose --episodes and --json_rows would otherwise clash with these."""
  flags.DEFINE_list("objects", [], "Task objects (default: every object of envs.scene.OBJECTS).")
  flags.DEFINE_list("along", ["0.01", "0.02", "0.025"],
                    "Errors [m] along the fingers' closing axis.")
  flags.DEFINE_list("across", ["0.01", "0.02", "0.025", "0.03"],
                    "Errors [m] across the closing axis.")
  flags.DEFINE_list("up", ["0.01", "0.015", "0.02", "0.03"], "Errors [m] upwards.")
  flags.DEFINE_list("combined", [], "Errors on several axes at once, each along:across:up [m], "
                    "e.g. 0.01:0.02:0.015.")
  flags.DEFINE_integer("episodes", 20, "Evaluation episodes per object and error.")
  flags.DEFINE_float("forgives", 0.9, "The success rate an error must keep to count as forgiven.")
  flags.DEFINE_integer("seed", 0, "Seed of the initial states.")
  flags.DEFINE_string("json_rows", "", "If set, write the rows as JSON here.")


def error_grid(along, across, up, combined=()) -> list[tuple[float, float, float]]:
  """No error first, then each axis's errors with the other two at zero, then the `combined`
  ones ("along:across:up" strings)."""
  grid = [(0.0, 0.0, 0.0)]
  grid += [(float(a), 0.0, 0.0) for a in along]
  grid += [(0.0, float(c), 0.0) for c in across]
  grid += [(0.0, 0.0, float(u)) for u in up]
  for entry in combined:
    parts = entry.split(":")
    if len(parts) != len(AXES):
      raise ValueError(f"a combined grasp error is along:across:up in metres, got {entry!r}")
    grid.append(tuple(float(p) for p in parts))
  return grid


def forgiven(rows, threshold: float) -> dict[str, dict[str, float]]:
  """{object: {axis: the largest error [m] of that axis such that it and every smaller error
  tested keep a success rate >= threshold}} (0 when the smallest does not)."""
  result = {}
  for row in rows:
    axis_errors = [(axis, e) for axis, e in zip(AXES, row["grasp_error_m"]) if e > 0]
    entry = result.setdefault(row["object"], {axis: [] for axis in AXES})
    if len(axis_errors) > 1:  # a combined error says nothing about one axis alone
      continue
    for axis, error in axis_errors:
      entry[axis].append((error, row["success_rate"]))
  tolerances = {}
  for obj, axes in result.items():
    tolerances[obj] = {}
    for axis, points in axes.items():
      largest = 0.0
      for error, rate in sorted(points):
        if rate < threshold:
          break
        largest = error
      tolerances[obj][axis] = largest
  return tolerances


def main(argv):
  del argv
  from benchmarks.common import markdown_table, write_json
  from envs import demonstrator, evaluation, scene, suites

  objects = FLAGS.objects or list(scene.OBJECTS)
  for obj in objects:
    scene.check_object(obj)
  suite = suites.get_suite("bin_sort")
  errors = error_grid(FLAGS.along, FLAGS.across, FLAGS.up, FLAGS.combined)
  rows = []
  for obj in objects:
    task = f"put the {obj} in the left bin"
    for error in errors:
      start = time.perf_counter()
      result = evaluation.evaluate_demonstrator(
          suite=suite, task=task, num_episodes=FLAGS.episodes, seed=FLAGS.seed, progress=False,
          demo_config=demonstrator.DemoConfig(noise=0.0, grasp_error=error))
      rows.append({"object": obj, "task": task, "grasp_error_m": list(error),
                   "lift_rate": result.lift_rate, "success_rate": result.success_rate,
                   "episodes": result.num_episodes,
                   "seconds": round(time.perf_counter() - start, 1)})
      print(rows[-1], flush=True)
  print(f"The noiseless demonstrator with a fixed grasp error, {FLAGS.episodes} episodes each; "
        "lifted / success")
  by_key = {(r["object"], tuple(r["grasp_error_m"])): r for r in rows}
  labels = ["none" if not any(e) else
            ", ".join(f"{axis} {100 * v:g} cm" for axis, v in zip(AXES, e) if v) for e in errors]
  print(markdown_table(
      ["grasp error", *objects],
      [(label, *(f"{by_key[(o, e)]['lift_rate']:.0%} / {by_key[(o, e)]['success_rate']:.0%}"
                 for o in objects)) for label, e in zip(labels, errors)]))
  if any(sum(e > 0 for e in error) == 1 for error in errors):
    tolerances = forgiven(rows, FLAGS.forgives)
    print(f"Largest error still succeeding in >= {FLAGS.forgives:.0%} of the episodes (cm):")
    print(markdown_table(["object", *AXES],
                         [(o, *(f"{100 * tolerances[o][a]:g}" for a in AXES)) for o in objects]))
  write_json(FLAGS.json_rows, rows)


if __name__ == "__main__":
  _define_flags()
  app.run(main)
