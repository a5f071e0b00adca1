"""How well checkpoint-selection rules pick the checkpoints that succeed, from the state probe's
rows (`experiments/probes/state_bc.py --learner=cql --checkpoints=N --json_rows=...`, several
files).

Issue 5 asks how well the selection metric predicts simulated success. The probe measures, at
each of a run's checkpoints, the table's selection score and the success rate; this reads those
rows back and, per run (file, demos, training, seed) whose checkpoints succeed at all, compares
the success of the checkpoint each rule picks, and Spearman's rho over the checkpoints between
the rule's value and success. The rules (higher is picked):
  spearman        the table's score: mean over held-out demos of rho(min_i Q_i(s_t, a_t), t)
  spearman_early  the earliest checkpoint whose score is within --early_margin of the run's best
  return_pearson  mean over held-out demos of Pearson's r between Q(s_t, a_t) and the demo's
                  discounted return G_t: "Q resembles a valid Q-function" with its shape, not
                  only its order (needs rows that hold the held-out curves, which the
                  probe writes since 2026-12-22)
  actor_spearman  the table's score with Q at the actor's actions instead of the demo's (idem)
  heldout_mse     minus the actor's held-out action MSE (the paper's rule for BC)
  last            the last checkpoint
and two references: a random checkpoint (the mean over them) and the best one (an upper bound
that binomial noise inflates).

  python -m experiments.probes.selection_rules benchmarks/results/state_probe/*_8ckpt.json
"""

from __future__ import annotations

import collections
import json
import os

import numpy as np
from absl import app, flags

from ptr_jax import selection_measures
from ptr_jax.selection_measures import pearson

flags.DEFINE_float("early_margin", 0.01,
                   "spearman_early: how far below the run's best score still counts.")
flags.DEFINE_string("summary_json", "", "If set, write the per-rule summary as JSON here.")
FLAGS = flags.FLAGS


def _curves_mean(row, measure) -> float | None:
  curves = row.get("heldout_curves")
  if not curves:
    return None
  return float(np.mean([measure(q, g, a) for q, g, a in
                        zip(curves["q_demo"], curves["return"], curves["q_actor"])]))


# Per checkpoint row: the rule's value (higher is picked), or None where the row lacks it.
VALUES = {
    "spearman": lambda row: row.get("selection_score"),
    "return_pearson": lambda row: _curves_mean(row, lambda q, g, a: pearson(q, g)),
    "actor_spearman": lambda row: _curves_mean(
        row, lambda q, g, a: selection_measures.spearman(a, np.arange(len(a)))),
    "heldout_mse": lambda row: -row["heldout_mse"],
    "last": lambda row: row["step"],
}
RULES = ("spearman", "spearman_early", "return_pearson", "actor_spearman", "heldout_mse", "last")


def runs(rows_by_file: dict[str, list[dict]]) -> list[tuple[str, list[dict]]]:
  """(name, checkpoint rows by step) for every run with two or more checkpoints whose
  checkpoints succeed at least once (elsewhere every rule picks a 0)."""
  found = []
  for path, rows in rows_by_file.items():
    groups = collections.defaultdict(list)
    for row in rows:
      groups[(row["demos"], row["training"], row["seed"])].append(row)
    for (demos, training, seed), group in sorted(groups.items()):
      group.sort(key=lambda row: row["step"])
      if len(group) >= 2 and max(row["success_rate"] for row in group) > 0:
        found.append((f"{os.path.basename(path)} {training} {demos} demos seed {seed}", group))
  return found


def _values(rule: str, group: list[dict]) -> list[float] | None:
  """`rule`'s value at each checkpoint of `group` (spearman_early reads the score), None where a
  row lacks it."""
  values = [VALUES["spearman" if rule == "spearman_early" else rule](row) for row in group]
  return None if any(value is None for value in values) else values


def _chosen(rule: str, values: list[float], margin: float) -> int:
  if rule == "spearman_early":
    return next(i for i, value in enumerate(values) if value >= max(values) - margin)
  return int(np.argmax(values))


def summarise(found, margin: float) -> list[dict]:
  """Per rule: the runs it applies to, the mean success of its picks, the mean over those runs
  of a random checkpoint's and the best checkpoint's success, and the mean rho(value, success)
  over each run's checkpoints (spearman_early: that of spearman)."""
  summary = []
  for rule in RULES:
    picked, randomly, best, rhos = [], [], [], []
    for _, group in found:
      values = _values(rule, group)
      if values is None:
        continue
      successes = [row["success_rate"] for row in group]
      picked.append(successes[_chosen(rule, values, margin)])
      randomly.append(np.mean(successes))
      best.append(max(successes))
      rhos.append(selection_measures.spearman(values, successes))
    mean = lambda values: float(np.mean(values)) if picked else None
    summary.append({"rule": rule, "runs": len(picked), "picked_success": mean(picked),
                    "random_success": mean(randomly), "best_success": mean(best),
                    "mean_rho_value_success": mean(rhos)})
  return summary


def main(argv):
  from benchmarks.common import markdown_table, write_json

  paths = argv[1:]
  if not paths:
    raise app.UsageError("give the state probe's JSON row files as arguments")
  rows_by_file = {}
  for path in paths:
    with open(path) as f:
      rows_by_file[path] = [row for row in json.load(f) if row.get("learner") == "cql"]
  found = runs(rows_by_file)
  if not found:
    raise app.UsageError("no CQL run with two or more checkpoints that succeed at all in "
                         f"{paths}")
  summary = summarise(found, FLAGS.early_margin)
  fmt = lambda value, spec: "n/a" if value is None else format(value, spec)
  print(markdown_table(
      ["rule", "runs", "success of its picks", "a random checkpoint's", "the best's",
       "mean rho(value, success)"],
      [(s["rule"], s["runs"], fmt(s["picked_success"], ".1%"), fmt(s["random_success"], ".1%"),
        fmt(s["best_success"], ".1%"), fmt(s["mean_rho_value_success"], ".2f"))
       for s in summary]))
  write_json(FLAGS.summary_json, summary)


if __name__ == "__main__":
  app.run(main)
