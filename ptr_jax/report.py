"""The report of a results table: one row per method aggregated over its seeds' run records
(`aggregate`), and <workdir>/report.md with the table, what each column measures, and the
figures of `report_plots` linked (`write_report`).

Per method the report gives the mean success rate over seeds with a 95% t-interval over seeds
(the paper's "95% CI"), the pooled Wilson interval over all episodes, the selection score of the
chosen checkpoints and their held-out action MSE, Spearman's rho between selection score and
success over checkpoints (when the runs set eval.every_checkpoint), the first grasp's measures,
the training steps and the wall time of a method-seed.
"""

from __future__ import annotations

import datetime
import os
from typing import Sequence

import numpy as np
from scipy import stats

from ptr_jax import report_plots, selection_measures

REPORT_FILE = "report.md"


def aggregate(records: Sequence[dict]) -> list[dict]:
  """One row per method (in first-seen order) from run records (method, seed, tasks with
  success_rate and num_episodes, selection_score, wall_seconds)."""
  from envs import wilson_interval  # pylint: disable=import-outside-toplevel
  rows = []
  for method in dict.fromkeys(record["method"] for record in records):
    runs = [record for record in records if record["method"] == method]
    rates = np.asarray([run["success_rate"] for run in runs])
    if len(rates) > 1:
      half_width = float(stats.t.ppf(0.975, len(rates) - 1) * rates.std(ddof=1)
                         / np.sqrt(len(rates)))
    else:
      half_width = float("nan")
    successes = sum(round(task["success_rate"] * task["num_episodes"])
                    for run in runs for task in run["tasks"])
    episodes = sum(task["num_episodes"] for run in runs for task in run["tasks"])

    def mean_recorded(key):  # over the seeds that recorded `key` (elementwise for lists)
      values = [run[key] for run in runs if run.get(key) is not None]
      return np.mean(values, axis=0).tolist() if values else None

    def mean_over_tasks(key):  # per seed the mean over its tasks' `key` (elementwise for
      # lists, where its tasks' lists align), then over seeds
      per_seed = []
      for run in runs:
        values = [task[key] for task in run["tasks"] if task.get(key) is not None]
        if values and len({np.shape(value) for value in values}) == 1:
          per_seed.append(np.mean(values, axis=0))
      return np.mean(per_seed, axis=0).tolist() if per_seed else None
    predictive = [run["selection_vs_success"]["spearman"] for run in runs
                  if (run.get("selection_vs_success") or {}).get("spearman") is not None]
    rows.append({
        "method": method, "seeds": [run["seed"] for run in runs],
        "success_rate": float(rates.mean()), "ci95_half_width": half_width,
        "pooled_wilson_95": wilson_interval(successes, episodes), "episodes": episodes,
        "selection_score": mean_recorded("selection_score"),
        "selection_vs_success": float(np.mean(predictive)) if predictive else None,
        **{key: mean_recorded(key) for key in ("heldout_action_mse", "heldout_action_mse_per_dim")
           + selection_measures.CRITIC_SHARES},
        # The first grasp (EvalResult): where the gripper first closes, and how often the
        # task's first object is lifted.
        "first_close_offset": mean_over_tasks("median_first_close_offset"),
        "first_close_height": mean_over_tasks("median_first_close_height"),
        "first_close_step": mean_over_tasks("median_first_close_step"),
        "lift_rate": mean_over_tasks("lift_rate"),
        # Each object -> container move held at some step (a two-stage task's first stage).
        "placed_rates": mean_over_tasks("placed_rates"),
        # Every object sorted into another's container (a sort with its bins exchanged).
        "swapped_rate": mean_over_tasks("swapped_rate"),
        "selected_steps": [run.get("step") for run in runs],
        "wall_seconds": float(np.mean([run["wall_seconds"] for run in runs])),
        "tasks": list(dict.fromkeys(task["task"] for run in runs for task in run["tasks"])),
        "devices": sorted({run.get("device", "unknown") for run in runs}),
        "dates": sorted({run["date"] for run in runs if run.get("date")}),  # UTC, when each ran
        "train_steps": sorted({_steps_text(run.get("train_steps")) for run in runs}),
        "total_steps": sorted({run["train_steps"]["pretrain"] + run["train_steps"]["finetune"]
                               for run in runs if run.get("train_steps")})})
  return rows


def utc_today() -> str:
  """Today's date in UTC (ISO), as the run records and the report write it."""
  return datetime.datetime.now(datetime.timezone.utc).date().isoformat()


def _steps_text(steps: dict | None) -> str:
  if not steps:
    return "n/a"
  return (f"{steps['pretrain']} + {steps['finetune']}" if steps["finetune"]
          else str(steps["pretrain"]))


def scale_text(rows: Sequence[dict], full_steps: int | None = None) -> str:
  """The scale of the runs behind `aggregate`'s rows, from the training steps each method-seed
  recorded (run.json), not from the config's name: a table whose step counts were overridden
  (benchmarks/device/table.sh's STEPS) is not at full scale. full_steps: the steps of a
  method-seed at full scale, against which the share is given."""
  totals = sorted({total for row in rows for total in row.get("total_steps", ())})
  if not totals:
    return "training steps not recorded"
  steps = (f"{totals[0]}" if len(totals) == 1 else f"{totals[0]} to {totals[-1]}")
  text = f"{steps} training steps per method-seed"
  if not full_steps:
    return text
  if totals == [full_steps]:
    return f"full, {text}"
  shares = [f"{100 * total / full_steps:.0f}%" for total in (totals[0], totals[-1])]
  share = shares[0] if len(totals) == 1 else f"{shares[0]} to {shares[1]}"
  return f"{text} ({share} of the full {full_steps})"


def _percent(value: float) -> str:
  return "n/a" if np.isnan(value) else f"{100 * value:.2f}"


def write_report(rows: Sequence[dict], workdir: str, *, title: str, setting: str = "",
                 full_steps: int | None = None, paper: dict | None = None, target_tasks: Sequence[str] = (),
                 missing: Sequence[str] = (), curves_file: str | None = None,
                 selection_file: str | None = None, rollouts_file: str | None = None,
                 learning: dict | None = None, learning_file: str | None = None) -> str:
  """<workdir>/report.md (the table, the target tasks, the device, the dates the runs finished
  (run.json's, absent in runs before 2026-12-22) and the date of writing) and report.png
  (bar chart), with the training-curves figure `curves_file`, the selection-vs-success figure
  `selection_file`, the learning-curves figure `learning_file` and the rollout frames
  `rollouts_file` (all in workdir) linked when given; `learning` (`report_plots.learning_curves`)
  adds each method's mean success rate at every evaluated checkpoint.
  The device is the one each method-seed ran on (its run.json), so a report aggregated
  elsewhere names the machine that did the work, and the scale is the runs' (`scale_text`, with
  `full_steps`), followed by the `setting` (networks, data, machine) when given.
  target_tasks: the suite's target tasks; a row evaluated on other tasks (`eval.tasks`) is marked
  as not comparable with the paper's numbers, which are shown only if some row is."""
  device = ", ".join(sorted({d for row in rows for d in row.get("devices", ())})) or "unknown"
  dates = sorted({d for row in rows for d in row.get("dates", ())})
  run_dates = ("not in their run.json" if not dates else dates[0] if len(dates) == 1
               else f"{dates[0]} to {dates[-1]}")
  lines = [f"# {title}", "",
           f"Scale: {scale_text(rows, full_steps)}{f'; {setting}' if setting else ''}. "
           f"Device: {device}. Runs (UTC dates): {run_dates}. "
           f"Report written: {utc_today()} (UTC).", "",
           "| method | seeds | success % (mean +- 95% CI over seeds) | pooled Wilson 95% "
           "| episodes | selection score | rho(score, success) "
           "| held-out action MSE (last dimension) | critic prefers demo % (to its gripper "
           "flipped; on the approach) | critic pulls actor to demo % "
           "| first close offset / height (cm) (control step) | lifted % "
           "| placed % (per object; swapped) "
           "| training steps | wall time / seed |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

  def number(value):
    return "n/a" if value is None else f"{value:.3f}"

  def percent_or_na(value):
    return "n/a" if value is None else f"{100 * value:.0f}"

  def placed(row):  # with the swapped share after a semicolon when recorded
    rates, swapped = row.get("placed_rates"), row.get("swapped_rate")
    text = "n/a" if not rates else " / ".join(f"{100 * rate:.0f}" for rate in rates)
    return text + ("" if swapped is None or not rates or len(rates) < 2
                   else f"; {100 * swapped:.0f}")

  def centimetres(value):
    return "n/a" if value is None else f"{100 * value:.1f}"

  def mse(row):  # with the last dimension's (WidowX's gripper) in brackets when recorded
    per_dim = row.get("heldout_action_mse_per_dim")
    return number(row.get("heldout_action_mse")) + (f" ({per_dim[-1]:.2f})" if per_dim else "")

  def close_step(row):  # the first close's control step in brackets when recorded
    step = row.get("first_close_step")
    return "" if step is None else f" ({step:.0f})"

  def prefers(row):  # with the flipped gripper's comparisons in brackets when recorded
    gripper = row.get("critic_prefers_demo_gripper")
    approach = row.get("critic_prefers_demo_gripper_approach")
    return (percent_or_na(row.get("critic_prefers_demo"))
            + ("" if gripper is None else f" ({percent_or_na(gripper)}"
               + ("" if approach is None else f"; {percent_or_na(approach)}") + ")"))
  other_tasks = [row for row in rows
                 if target_tasks and row.get("tasks") and list(row["tasks"]) != list(target_tasks)]
  for row in rows:
    low, high = row["pooled_wilson_95"]
    mark = " *" if row in other_tasks else ""
    lines.append(f"| {row['method']}{mark} | {len(row['seeds'])} | "
                 f"{_percent(row['success_rate'])} +- {_percent(row['ci95_half_width'])} | "
                 f"[{100 * low:.1f}, {100 * high:.1f}] | "
                 f"{row['episodes']} | {number(row['selection_score'])} | "
                 f"{number(row['selection_vs_success'])} | "
                 f"{mse(row)} | "
                 f"{prefers(row)} | {percent_or_na(row.get('critic_pulls_to_demo'))} | "
                 f"{centimetres(row.get('first_close_offset'))} / "
                 f"{centimetres(row.get('first_close_height'))}{close_step(row)} | "
                 f"{percent_or_na(row.get('lift_rate'))} | "
                 f"{placed(row)} | "
                 f"{', '.join(row.get('train_steps', ['n/a']))} | "
                 f"{row['wall_seconds'] / 60:.1f} min |")
  lines += ["", "Selection score (of the selected checkpoints, mean over seeds): for CQL "
            "methods the mean Spearman rho between Q(s_t, a_t) and t over held-out target "
            "demos; for BC methods minus their held-out action MSE (the paper's BC selection). "
            "Held-out action MSE: the selected policy's deterministic actions against the "
            "demonstrated ones (normalised to [-1, 1]) on those demos, mean over the action "
            "dimensions, and in brackets that of the last dimension alone (the gripper's +-1 "
            "command on the WidowX: a wrong sign costs 4). Critic prefers demo % "
            "(CQL methods): the share of those demos' steps at which the selected critic "
            "values the demonstrated action above its actor's deterministic one; high with a "
            "poor action MSE, the actor falls short of what its critic ranks first; in "
            "brackets, the share at which it values the demonstrated action above the same "
            "action with the gripper command flipped (open for close): high with a poor "
            "gripper MSE, the critic knows when to grasp and the actor does not follow; after "
            "the semicolon, that share over the demos' approach alone, the steps before their "
            "first close command: high while the policy closes early, the actor does not "
            "follow its critic on the approach. Critic "
            "pulls actor to demo % (CQL methods): the share of those steps at which the "
            "critic's gradient dQ/da at the actor's action points toward the demonstrated "
            "action; low while the critic prefers the demo, gradient ascent on Q, the actor's "
            "update, does not lead it there. First close "
            "offset / height: how far (horizontally) the EEF is from the centre of the task's "
            "first object when the policy first commands the gripper to close, and how high "
            "above it (negative: below), medians over the episodes that close it, mean over "
            "tasks and seeds (the scripted demonstrator: within about 1 cm of it both ways); "
            "in brackets the control step of that first close command (0: the first action), "
            "median over those episodes, mean over tasks and seeds. "
            "Lifted %: the share of episodes that raise that object 3 cm or more above its "
            "start (the first grasp held), mean over tasks and seeds. Placed % (per object): "
            "for each of the task's object -> container moves in order, the share of episodes "
            "in which it held at some step (success needs all of them at once), mean over "
            "tasks and seeds; after the semicolon (two-object tasks, where the runs recorded it), "
            "the share of episodes "
            "in which every object lay in another's container at once: a sort with its bins "
            "exchanged, the failure of a policy that ignores which object goes where."]
  selected = [f"{row['method']} " + ", ".join("n/a" if step is None else str(step)
                                             for step in row["selected_steps"])
              for row in rows if row.get("selected_steps")]
  if selected:
    lines += ["", "Selected checkpoints (step, per seed): " + "; ".join(selected) + "."]
  devices_per_row = [tuple(row.get("devices", ())) for row in rows]
  if len(set(devices_per_row)) > 1:  # the rows ran on different machines: say which where
    lines += ["", "Devices: " + "; ".join(
        f"{row['method']} {', '.join(devices) or 'unknown'}"
        for row, devices in zip(rows, devices_per_row)) + "."]
  if missing:
    lines += ["", "Not finished (not in the table): " + ", ".join(missing) + "."]
  if target_tasks:
    lines += ["", "The suite's target tasks: " + "; ".join(target_tasks) + "."]
  for row in other_tasks:
    lines += ["", f"\\* {row['method']} was evaluated on other tasks (`eval.tasks`): "
              + "; ".join(row["tasks"]) + ". Not comparable with the paper's numbers."]
  if paper and len(other_tasks) < len(rows):
    lines += ["", "Paper (Table 7, simulated bin-sort, success % +- 95% CI): " + ", ".join(
        f"{method} {mean:.2f} +- {half:.2f}" for method, (mean, half) in paper.items())]
  lines += ["", f"![success rates]({report_plots.CHART_FILE})"]
  if curves_file:
    lines += ["", "Training curves (mean over seeds, the seeds' range shaded; dotted: the end of "
              "pre-training):", "", f"![training curves]({curves_file})"]
  if learning:
    lines += ["", "Success by checkpoint (mean over seeds; where each method plateaus):", ""]
    lines += [f"- {method}: " + ", ".join(
        f"{step}: {100 * rate:.0f}%" for step, rate in zip(curve["steps"],
                                                          curve["success"].mean(axis=0)))
              for method, curve in learning.items()]
  if learning_file:
    lines += ["", f"![learning curves]({learning_file})"]
  if selection_file:
    lines += ["", "Selection score against success at every scored checkpoint (a panel per "
              "method, a line per seed, the selected checkpoint ringed):", "",
              f"![selection vs success]({selection_file})"]
  if rollouts_file:
    lines += ["", "Rollouts (the first evaluation episode of each method's first seed, with how "
              "it ended; the control step under each frame):", "",
              f"![rollouts]({rollouts_file})"]
  lines.append("")
  path = os.path.join(workdir, REPORT_FILE)
  with open(path, "w", encoding="utf-8") as file:
    file.write("\n".join(lines))

  report_plots.plot_success_rates(rows, workdir, title=title)
  return path
