r"""Which evaluation initial states do policies fail from, and what do those states share?

Reads the eval.json of several evaluated runs of one suite (the same evaluation seed: the same
initial states, episode i of each run starts from state i), counts per initial state the runs
that failed from it (not successful within --limit steps), and correlates the counts with what
describes a state: the first task object's x, y and yaw, |yaw|, the arm's start offset, and
how many steps the noisy demonstrator takes from it (--demos per state, the data's noise).
Failures that many runs share in states the demonstrator needs longer for point at the task's
reach and the step limit, not at one run's luck.

  python -m experiments.probes.failure_states --suite=pick_place \
      --eval_json='runs/calibrate/pick_place*/bc_target_only/seed_*/pretrain/eval.json'
"""

from __future__ import annotations

import glob
import json

import numpy as np
from absl import app, flags

FLAGS = flags.FLAGS


def _define_flags():
  """Defined when run as a program only (tests import the probes side by side)."""
  flags.DEFINE_string("suite", "pick_place", "The suite the runs were evaluated on.")
  flags.DEFINE_list("eval_json", [], "eval.json files or glob patterns, comma separated.")
  flags.DEFINE_integer("limit", 0, "Count success within this many steps (0: the suite's).")
  flags.DEFINE_integer("demos", 4, "Noisy demonstrations per initial state for its length.")
  flags.DEFINE_integer("seed", 0, "The evaluation seed the runs used (the table's is 0).")


def failure_counts(records: list[dict], limit: int) -> np.ndarray:
  """(episodes,) per initial state the number of records whose episode from it failed: no
  success, or success after `limit` steps. Every record must have the same episode count."""
  lengths = {len(record["episodes"]) for record in records}
  if len(lengths) != 1:
    raise ValueError(f"the runs evaluated different numbers of episodes {sorted(lengths)}: "
                     "their initial states differ")
  return np.sum([[not (episode["success"] and episode["success_step"] <= limit)
                  for episode in record["episodes"]] for record in records], axis=0)


def correlations(counts: np.ndarray, features: dict[str, np.ndarray]) -> dict[str, float]:
  """Pearson's r of the failure counts with each feature (nan for a constant one)."""
  result = {}
  for name, values in features.items():
    if np.std(values) == 0 or np.std(counts) == 0:
      result[name] = float("nan")
    else:
      result[name] = float(np.corrcoef(counts, values)[0, 1])
  return result


def _records(patterns: list[str]) -> list[dict]:
  paths = sorted({path for pattern in patterns for path in glob.glob(pattern)})
  if not paths:
    raise app.UsageError(f"--eval_json matched no file: {patterns}")
  records = []
  for path in paths:
    with open(path, encoding="utf-8") as file:
      task = json.load(file)["tasks"][0]
    if "episodes" not in task:
      raise app.UsageError(f"{path} has no per-episode records (evaluated before they existed)")
    records.append(task)
  return records


def main(argv):
  del argv
  # pylint: disable=import-outside-toplevel
  from envs import demonstrator, evaluation, generation, suites, vector_env
  suite = suites.get_suite(FLAGS.suite)
  task = suite.target_tasks[0]
  setup, max_steps = suite.setup(task), suite.max_steps(task)
  records = _records(FLAGS.eval_json)
  counts = failure_counts(records, FLAGS.limit or max_steps)
  states = evaluation.eval_initial_states(setup, len(counts), FLAGS.seed)
  env = vector_env.VectorEnv(setup, 1, image_size=None)
  try:
    lengths = np.array([np.mean([len(generation.record(
        env, state, np.random.default_rng([index, demo]), 2 * max_steps,
        demonstrator.DemoConfig()).actions) for demo in range(FLAGS.demos)])
        for index, state in enumerate(states)])
  finally:
    env.close()
  poses = np.array([state.object_poses[0] for state in states])
  offsets = np.array([state.eef_offset for state in states])
  features = {"object x": poses[:, 0], "object y": poses[:, 1], "object yaw": poses[:, 2],
              "|object yaw|": np.abs(poses[:, 2]), "arm start x": offsets[:, 0],
              "arm start y": offsets[:, 1], "arm start z": offsets[:, 2],
              "demonstrator steps": lengths}
  print(f"{len(records)} runs x {len(counts)} initial states; failures per state: "
        f"{np.bincount(counts, minlength=len(records) + 1).tolist()} (index: runs failed)")
  for name, r in correlations(counts, features).items():
    print(f"  r(failures, {name}) = {r:+.2f}")
  many, few = counts >= len(records) / 2, counts <= len(records) / 6
  for label, group in (("failed by >= half the runs", many), ("by <= a sixth", few)):
    if group.any():
      print(f"  states {label}: {int(group.sum())}, demonstrator steps {lengths[group].mean():.1f}")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
