"""Reproduce a results table: every method x seed through pre-training, fine-tuning, checkpoint
selection and simulated evaluation, then one markdown report with a bar chart and the training
curves.

    rows = reproduce.run_table(table_config, workdir)   # table_config: ptr_sim.py:table

Layout: <workdir>/<method>/seed_<seed>/ is one experiment workdir (pretrain/, finetune/, with
selection.json and eval.json inside); <workdir>/report.md and report.png aggregate them. A
finished method-seed (its run.json exists) is not run again, and an interrupted one resumes from
its checkpoints, so re-running the command completes the table. <workdir>/training.png plots
each method's training curves (CURVE_METRICS) over both phases, and <workdir>/rollouts.png
frames of each method's first evaluation episode. AW-BC seeds use the PTR run of
the same seed as their frozen critic, so PTR runs first. With table_config.vmap_seeds a
method's seeds train together as one seed-vmapped update (`run_method_seeds`).

Per method the report gives the mean success rate over seeds with a 95% t-interval over seeds
(the paper's "95% CI"), the pooled Wilson interval over all episodes, the selection score of the
chosen checkpoints and their held-out action MSE, Spearman's rho between selection score and
success over checkpoints (when the runs set eval.every_checkpoint, also drawn in
selection_vs_success.png), and the wall time of a method-seed.
"""

from __future__ import annotations

import datetime
import json
import os
import shutil
import time
from typing import Sequence

import jax
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from scipy import stats

from ptr_jax import evaluation, metrics_writer, selection, train

RUN_FILE = "run.json"
REPORT_FILE = "report.md"
CHART_FILE = "report.png"
CURVES_FILE = "training.png"
SELECTION_PLOT_FILE = "selection_vs_success.png"
ROLLOUTS_FILE = "rollouts.png"
ROLLOUT_FRAMES = 10  # frames per method in rollouts.png, evenly spaced over the episode
# The training curves of the report: a CQL method's Q(s, a_data) and the share of its actor's
# deterministic action dimensions at the bounds (saturated tanh), and a BC method's loss.
CURVE_METRICS = (("train/q_data", "CQL: mean Q(s, a_data)"),
                 ("train/actor_at_bound", "CQL: actor's actions at the bounds (share)"),
                 ("train/actor_bc", "CQL: actor's ||tanh(mean) - a||^2 (as BC's loss)"),
                 ("train/bc_loss", "BC: loss"))


def run_method_seed(config, workdir: str, *, progress: bool = True) -> dict:
  """pretrain -> finetune (if the method has one) -> select -> evaluate in `workdir`; returns
  the eval record plus wall_seconds, also written to <workdir>/run.json."""
  return run_method_seeds([config], [workdir], progress=progress)[0]


def run_method_seeds(configs: Sequence, workdirs: Sequence[str], *,
                     progress: bool = True) -> list[dict]:
  """`run_method_seed` for several seeds of one method, trained together (one seed-vmapped
  update, `train.run_seeds`), then selected and evaluated one by one. Seeds whose run.json
  exists are read, not run; a finished seed whose config asks for eval.every_checkpoint and
  whose record lacks it has its other scored checkpoints evaluated (no training) and its
  run.json updated, so the selection-vs-success measurement can follow a table on the same
  checkpoints. A seed's wall_seconds is its share of the joint training time (the phases' wall
  time over every invocation that resumed them, as their checkpoints record it) plus its own
  selection and evaluation (not counting such a later evaluation)."""
  paths = [os.path.join(workdir, RUN_FILE) for workdir in workdirs]
  todo = [index for index, path in enumerate(paths) if not os.path.exists(path)]
  if todo:
    todo_configs, todo_dirs = [configs[i] for i in todo], [workdirs[i] for i in todo]
    phases = ["pretrain"] + (["finetune"] if todo_configs[0].finetune.enabled else [])
    train_seconds = sum(train.run_seeds(todo_configs, todo_dirs, phase, progress=progress)[0]
                        .train_seconds for phase in phases)
    for index in todo:
      config, start = configs[index], time.perf_counter()
      selection.run(config, workdirs[index], progress=progress)
      record = evaluation.run(config, workdirs[index], progress=progress)
      record["wall_seconds"] = train_seconds / len(todo) + time.perf_counter() - start
      record["seeds_trained_together"] = len(todo)
      record["device"] = jax.devices()[0].device_kind
      record["date"] = _utc_today()
      record["train_steps"] = {
          "pretrain": config.pretrain.num_steps,
          "finetune": config.finetune.num_steps if config.finetune.enabled else 0}
      with open(paths[index], "w", encoding="utf-8") as file:
        json.dump(record, file, indent=1)
  records = []
  for config, workdir, path in zip(configs, workdirs, paths):
    with open(path, encoding="utf-8") as file:
      record = json.load(file)
    if config.eval.every_checkpoint and "selection_vs_success" not in record:
      record["selection_vs_success"] = evaluation.add_selection_vs_success(
          config, workdir, progress=progress)
      with open(path, "w", encoding="utf-8") as file:
        json.dump(record, file, indent=1)
    records.append(record)
  return records


def method_names(methods) -> list[str]:
  """Method names from a tuple of names or from the command line's spellings, which reach the
  config as a string or a 1-tuple: ptr,bc_finetune | (ptr,bc_finetune) | ('ptr', 'bc_finetune')."""
  entries = [methods] if isinstance(methods, str) else list(methods)
  names = []
  for entry in entries:
    names += [name.strip(" '\"()[]") for name in entry.split(",")]
  return [name for name in names if name]


def _ordered_methods(methods: Sequence[str]) -> list[str]:
  """PTR first: AW-BC reads the PTR run of its seed."""
  return sorted(methods, key=lambda method: method != "ptr")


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
           + selection.CRITIC_SHARES},
        # The first grasp (EvalResult): where the gripper first closes, and how often the
        # task's first object is lifted.
        "first_close_offset": mean_over_tasks("median_first_close_offset"),
        "first_close_height": mean_over_tasks("median_first_close_height"),
        "first_close_step": mean_over_tasks("median_first_close_step"),
        "lift_rate": mean_over_tasks("lift_rate"),
        # Each object -> container move held at some step (a two-stage task's first stage).
        "placed_rates": mean_over_tasks("placed_rates"),
        "selected_steps": [run.get("step") for run in runs],
        "wall_seconds": float(np.mean([run["wall_seconds"] for run in runs])),
        "tasks": list(dict.fromkeys(task["task"] for run in runs for task in run["tasks"])),
        "devices": sorted({run.get("device", "unknown") for run in runs}),
        "dates": sorted({run["date"] for run in runs if run.get("date")}),  # UTC, when each ran
        "train_steps": sorted({_steps_text(run.get("train_steps")) for run in runs})})
  return rows


def _utc_today() -> str:
  return datetime.datetime.now(datetime.timezone.utc).date().isoformat()


def _steps_text(steps: dict | None) -> str:
  if not steps:
    return "n/a"
  return (f"{steps['pretrain']} + {steps['finetune']}" if steps["finetune"]
          else str(steps["pretrain"]))


def _percent(value: float) -> str:
  return "n/a" if np.isnan(value) else f"{100 * value:.2f}"


def write_report(rows: Sequence[dict], workdir: str, *, title: str, scale: str,
                 paper: dict | None = None, target_tasks: Sequence[str] = (),
                 missing: Sequence[str] = (), curves_file: str | None = None,
                 selection_file: str | None = None, rollouts_file: str | None = None) -> str:
  """<workdir>/report.md (the table, the target tasks, the device, the dates the runs finished
  (run.json's, absent in runs before 2026-12-22) and the date of writing) and report.png
  (bar chart), with the training-curves figure `curves_file`, the selection-vs-success figure
  `selection_file` and the rollout frames `rollouts_file` (all in workdir) linked when given.
  The device is the one each method-seed ran on (its run.json), so a report aggregated
  elsewhere names the machine that did the work.
  target_tasks: the suite's target tasks; a row evaluated on other tasks (`eval.tasks`) is marked
  as not comparable with the paper's numbers, which are shown only if some row is."""
  device = ", ".join(sorted({d for row in rows for d in row.get("devices", ())})) or "unknown"
  dates = sorted({d for row in rows for d in row.get("dates", ())})
  run_dates = ("not in their run.json" if not dates else dates[0] if len(dates) == 1
               else f"{dates[0]} to {dates[-1]}")
  lines = [f"# {title}", "",
           f"Scale: {scale}. Device: {device}. Runs (UTC dates): {run_dates}. "
           f"Report written: {_utc_today()} (UTC).", "",
           "| method | seeds | success % (mean +- 95% CI over seeds) | pooled Wilson 95% "
           "| episodes | selection score | rho(score, success) "
           "| held-out action MSE (last dimension) | critic prefers demo % (to its gripper "
           "flipped; on the approach) | critic pulls actor to demo % "
           "| first close offset / height (cm) (control step) | lifted % | placed % (per object) "
           "| training steps | wall time / seed |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

  def number(value):
    return "n/a" if value is None else f"{value:.3f}"

  def percent_or_na(value):
    return "n/a" if value is None else f"{100 * value:.0f}"

  def placed(rates):
    return "n/a" if not rates else " / ".join(f"{100 * rate:.0f}" for rate in rates)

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
                 f"{placed(row.get('placed_rates'))} | "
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
            "tasks and seeds."]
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
  lines += ["", f"![success rates]({CHART_FILE})"]
  if curves_file:
    lines += ["", "Training curves (mean over seeds, the seeds' range shaded; dotted: the end of "
              "pre-training):", "", f"![training curves]({curves_file})"]
  if selection_file:
    lines += ["", "Selection score against success at every scored checkpoint (a panel per "
              "method, a line per seed, the selected checkpoint ringed):", "",
              f"![selection vs success]({selection_file})"]
  if rollouts_file:
    lines += ["", "Rollouts (the first evaluation episode of each method's first seed; the "
              "control step under each frame):", "", f"![rollouts]({rollouts_file})"]
  lines.append("")
  path = os.path.join(workdir, REPORT_FILE)
  with open(path, "w", encoding="utf-8") as file:
    file.write("\n".join(lines))

  figure = Figure(figsize=(1.0 + 0.9 * len(rows), 3.2), constrained_layout=True)
  FigureCanvasAgg(figure)
  ax = figure.subplots()
  positions = np.arange(len(rows))
  errors = [0.0 if np.isnan(row["ci95_half_width"]) else 100 * row["ci95_half_width"]
            for row in rows]
  ax.bar(positions, [100 * row["success_rate"] for row in rows], yerr=errors, capsize=3,
         color=["tab:red" if row["method"] == "ptr" else "tab:gray" for row in rows])
  ax.set_xticks(positions, [row["method"] for row in rows], rotation=35, ha="right", fontsize=8)
  ax.set_ylabel("success rate (%)")
  ax.set_title(title, fontsize=9)
  figure.savefig(os.path.join(workdir, CHART_FILE), dpi=110)
  return path


def _seed_dir(workdir: str, method: str, seed: int) -> str:
  """<workdir>/<method>/seed_<seed>: one method-seed's experiment workdir in a table."""
  return os.path.join(workdir, method, f"seed_{seed}")


def _table_methods(table_config) -> list[str]:
  methods = _ordered_methods(method_names(table_config.methods) or list(table_config.runs.keys()))
  unknown = set(methods) - set(table_config.runs.keys())
  if unknown:
    raise ValueError(f"table_config.methods names unknown methods {sorted(unknown)}; known: "
                     f"{sorted(table_config.runs.keys())}")
  return methods


def training_curves(workdir: str, records: Sequence[dict]) -> dict:
  """{metric: {method: (steps, values per seed)}} from the method-seeds' metrics.jsonl (both
  phases; fine-tuning steps continue the pre-training count), for the metrics of
  CURVE_METRICS that a method logs."""
  curves = {metric: {} for metric, _ in CURVE_METRICS}
  for record in records:
    run_dir = _seed_dir(workdir, record["method"], record["seed"])
    logged = []
    for phase in train.PHASES:
      path = os.path.join(train.phase_workdir(run_dir, phase), metrics_writer.JSONL_FILE)
      if os.path.exists(path):
        logged += metrics_writer.read_jsonl(path)
    for metric in curves:
      points = sorted({entry["step"]: float(entry[metric]) for entry in logged  # "nan" too
                       if entry.get(metric) is not None}.items())
      if points:
        curves[metric].setdefault(record["method"], []).append(np.asarray(points).T)
  return {metric: methods for metric, methods in curves.items() if methods}


def plot_training_curves(workdir: str, records: Sequence[dict]) -> str | None:
  """<workdir>/training.png: each method's curves of CURVE_METRICS over training steps, the mean
  over seeds with the seeds' range shaded and the end of pre-training dotted. None (no file)
  when no run logged them."""
  curves = training_curves(workdir, records)
  if not curves:
    return None
  phase_ends = {record["method"]: record["train_steps"]["pretrain"] for record in records
                if record.get("train_steps", {}).get("finetune")}
  figure = Figure(figsize=(5.0 * len(curves), 3.4), constrained_layout=True)
  FigureCanvasAgg(figure)
  titles = dict(CURVE_METRICS)
  for ax, (metric, methods) in zip(np.atleast_1d(figure.subplots(1, len(curves))),
                                   curves.items()):
    for method, seeds in methods.items():
      length = min(steps.size for steps, _ in seeds)  # a resumed seed may have logged more
      steps = seeds[0][0][:length]
      values = np.stack([values[:length] for _, values in seeds])
      line, = ax.plot(steps, values.mean(axis=0), label=method, lw=1.2)
      ax.fill_between(steps, values.min(axis=0), values.max(axis=0), color=line.get_color(),
                      alpha=0.2, lw=0)
      if method in phase_ends:
        ax.axvline(phase_ends[method], color=line.get_color(), ls=":", lw=0.8)
    ax.set_xlabel("training step")
    ax.set_title(titles[metric], fontsize=9)
    ax.legend(fontsize=7)
  path = os.path.join(workdir, CURVES_FILE)
  figure.savefig(path, dpi=110)
  return path


def plot_selection_vs_success(workdir: str, records: Sequence[dict]) -> str | None:
  """<workdir>/selection_vs_success.png: for every method-seed evaluated at every checkpoint
  (eval.every_checkpoint), success rate against selection score over its checkpoints, the
  selected one ringed; one panel per method, since the CQL and BC scores have different scales.
  None (no file) when no record has that evaluation."""
  panels = selection_panels(records)
  if not panels:
    return None
  figure = Figure(figsize=(3.2 * len(panels) + 0.6, 3.4), constrained_layout=True)
  FigureCanvasAgg(figure)
  axes = figure.subplots(1, len(panels), sharey=True, squeeze=False)[0]
  for ax, (method, runs) in zip(axes, panels.items()):
    for record in runs:
      measured = record["selection_vs_success"]
      order = np.argsort(measured["scores"])
      scores = np.asarray(measured["scores"])[order]
      rates = 100 * np.asarray(measured["success_rates"])[order]
      rho = measured["spearman"]
      label = f"seed {record['seed']}, rho " + ("n/a" if rho is None else f"{rho:.2f}")
      line, = ax.plot(scores, rates, "o-", ms=3, lw=0.8, label=label)
      if record["step"] in measured["steps"]:
        index = measured["steps"].index(record["step"])
        ax.plot(measured["scores"][index], 100 * measured["success_rates"][index], "o", ms=9,
                mfc="none", color=line.get_color())
    ax.set_title(method, fontsize=9)
    ax.set_xlabel("selection score", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=6)
  axes[0].set_ylabel("success rate (%)")
  path = os.path.join(workdir, SELECTION_PLOT_FILE)
  figure.savefig(path, dpi=110)
  return path


def selection_panels(records: Sequence[dict]) -> dict[str, list[dict]]:
  """{method: its records with an every-checkpoint evaluation}, in the records' order of
  methods: the panels of `plot_selection_vs_success`."""
  panels: dict[str, list[dict]] = {}
  for record in records:
    if record.get("selection_vs_success"):
      panels.setdefault(record["method"], []).append(record)
  return panels


def rollout_frames(workdir: str, records: Sequence[dict],
                   num_frames: int = ROLLOUT_FRAMES) -> dict[str, tuple[np.ndarray, np.ndarray]]:
  """{method: (steps, frames)}: `num_frames` evenly spaced frames (uint8, (n, H, W, 3)) of the
  first rollout GIF of each method's lowest seed, and their control steps. A record names its
  GIFs where they were written (maybe another machine): they are looked for under the
  method-seed's directory in `workdir` first. Methods without a GIF are left out."""
  import imageio.v3 as iio  # pylint: disable=import-outside-toplevel
  rollouts = {}
  for record in sorted(records, key=lambda record: record["seed"]):
    if record["method"] in rollouts:
      continue
    videos = [video for task in record.get("tasks", ()) for video in task.get("video_paths", ())]
    if not videos:
      continue
    phase, _, name = videos[0].split(os.sep)[-3:]  # <phase>/videos/<name>
    local = os.path.join(_seed_dir(workdir, record["method"], record["seed"]), phase, "videos",
                         name)
    path = local if os.path.exists(local) else videos[0]
    if not os.path.exists(path):
      continue
    frames = iio.imread(path)[..., :3]
    steps = np.linspace(0, len(frames) - 1, min(num_frames, len(frames))).round().astype(int)
    rollouts[record["method"]] = (steps, frames[steps])
  return rollouts


def plot_rollouts(workdir: str, records: Sequence[dict]) -> str | None:
  """<workdir>/rollouts.png: a row of `rollout_frames` per method, labelled with the control
  steps. None (no file) when no run wrote a GIF."""
  rollouts = rollout_frames(workdir, records)
  if not rollouts:
    return None
  width = max(frames.shape[0] for _, frames in rollouts.values())
  figure = Figure(figsize=(1.0 + 0.9 * width, 0.25 + 0.95 * len(rollouts)),
                  constrained_layout=True)
  FigureCanvasAgg(figure)
  for ax, (method, (steps, frames)) in zip(np.atleast_1d(figure.subplots(len(rollouts), 1)),
                                           rollouts.items()):
    ax.imshow(np.concatenate(list(frames), axis=1))
    size = frames.shape[2]
    ax.set_xticks(size * np.arange(len(steps)) + size / 2, [str(step) for step in steps],
                  fontsize=6)
    ax.set_yticks([])
    ax.set_ylabel(method, fontsize=7, rotation=0, ha="right", va="center")
  path = os.path.join(workdir, ROLLOUTS_FILE)
  figure.savefig(path, dpi=110)
  return path


def _report(table_config, workdir: str, records: Sequence[dict],
            missing: Sequence[str] = ()) -> list[dict]:
  rows = aggregate(records)
  curves = plot_training_curves(workdir, records)
  selection_plot = plot_selection_vs_success(workdir, records)
  rollouts = plot_rollouts(workdir, records)
  from envs import suites  # pylint: disable=import-outside-toplevel
  write_report(rows, workdir, title=f"PTR simulated table: {table_config.suite}",
               scale=table_config.scale, paper=dict(table_config.paper),
               target_tasks=suites.get_suite(table_config.suite).target_tasks, missing=missing,
               curves_file=curves and os.path.basename(curves),
               selection_file=selection_plot and os.path.basename(selection_plot),
               rollouts_file=rollouts and os.path.basename(rollouts))
  return rows


def seed_config(table_config, workdir: str, method: str, seed: int):
  """The experiment config of one method-seed of the table. AW-BC without an awbc_workdir of its
  own weights with the table's PTR run of the same seed, so its frozen networks are the table's
  PTR agent, with any `--config.runs.ptr.agent...` overrides."""
  config = table_config.runs[method].copy_and_resolve_references()
  config.seed = seed
  if config.agent.kind == "bc" and config.agent.awbc.enabled and not config.awbc_workdir:
    config.awbc_workdir = train.phase_workdir(_seed_dir(workdir, "ptr", seed), "finetune")
    config.agent.awbc.agent = table_config.runs.ptr.agent.copy_and_resolve_references()
  return config


def run_table(table_config, workdir: str, *, progress: bool = True) -> list[dict]:
  """Runs table_config.methods (empty: every entry of table_config.runs) for every seed of
  table_config.seeds, writes the report and returns its rows. table_config.vmap_seeds trains a
  method's seeds together (`run_method_seeds`), one seed after the other otherwise."""
  records = []
  for method in _table_methods(table_config):
    configs = [seed_config(table_config, workdir, method, seed) for seed in table_config.seeds]
    run_dirs = [_seed_dir(workdir, method, seed) for seed in table_config.seeds]
    if table_config.get("vmap_seeds"):
      records += run_method_seeds(configs, run_dirs, progress=progress)
    else:
      records += [run_method_seed(config, run_dir, progress=progress)
                  for config, run_dir in zip(configs, run_dirs)]
  return _report(table_config, workdir, records)


def report_table(table_config, workdir: str) -> tuple[list[dict], list[str]]:
  """The report of the method-seeds that have finished (their run.json exists), training
  nothing: for a table assembled from runs made elsewhere (one GPU command per method, say).
  Returns (rows, the "<method>/seed_<seed>" runs still missing)."""
  records, missing = [], []
  for method in _table_methods(table_config):
    for seed in table_config.seeds:
      path = os.path.join(_seed_dir(workdir, method, seed), RUN_FILE)
      if not os.path.exists(path):
        missing.append(f"{method}/seed_{seed}")
        continue
      with open(path, encoding="utf-8") as file:
        records.append(json.load(file))
  if not records:
    raise FileNotFoundError(f"no finished method-seed ({RUN_FILE}) under {workdir}")
  return _report(table_config, workdir, records, missing), missing


def generate_suite_data(suite: str, data_dir: str, *, size: str, image_size: int = 64,
                        seed: int = 0, heldout_seed: int = 1, workers: int = 1) -> None:
  """Writes what the sim configs read: <data_dir>/<prior>.npz and <target>.npz (seed) and
  <data_dir>/heldout/<target>.npz (heldout_seed), as launch.generate_data --format=npz names
  them; files that exist are kept."""
  from envs import generation, suites  # pylint: disable=import-outside-toplevel
  suite_spec = suites.get_suite(suite)
  outputs = ((suite_spec.prior, data_dir, seed), (suite_spec.target, data_dir, seed),
             (suite_spec.target, os.path.join(data_dir, "heldout"), heldout_seed))
  for spec, directory, dataset_seed in outputs:
    name = spec.name if size == "full" else f"{spec.name}_{size}"
    path = os.path.join(directory, f"{name}.npz")
    if os.path.exists(path):
      continue
    episodes, _ = generation.generate(generation.dataset_jobs(spec, size), seed=dataset_seed,
                                      image_size=image_size, workers=workers, description=name)
    generation.save_episodes(path, episodes)


def quickstart(table_config, workdir: str) -> str:
  """`make quickstart`: generate the smoke-sized suite data under <workdir>/data (it sets
  table_config.data_dir, which every run shares), run the table (PTR and BC finetune at the
  quickstart scale), and add PTR's Q-vs-time plot, its actions against a held-out demo's and a
  rollout GIF to <workdir>/report.md.
  Returns the report path."""
  table_config.data_dir = os.path.join(workdir, "data")
  generate_suite_data(table_config.suite, table_config.data_dir, size="smoke")
  run_table(table_config, workdir)
  ptr_finetune = train.phase_workdir(os.path.join(workdir, "ptr", "seed_0"), "finetune")
  extras = ["## PTR, seed 0", ""]
  q_plot = os.path.join(ptr_finetune, selection.PLOT_FILE)
  if os.path.exists(q_plot):
    shutil.copy(q_plot, os.path.join(workdir, "ptr_q_curves.png"))
    extras += ["Q over the held-out target demonstrations for each fine-tuning checkpoint:", "",
               "![PTR Q vs time](ptr_q_curves.png)", ""]
  actions_plot = os.path.join(ptr_finetune, selection.ACTIONS_PLOT_FILE)
  if os.path.exists(actions_plot):
    shutil.copy(actions_plot, os.path.join(workdir, "ptr_actions.png"))
    extras += ["The selected checkpoint's actions against a held-out demonstration's:", "",
               "![PTR actions](ptr_actions.png)", ""]
  with open(os.path.join(ptr_finetune, evaluation.EVAL_FILE), encoding="utf-8") as file:
    videos = [video for task in json.load(file)["tasks"] for video in task["video_paths"]]
  if videos:
    shutil.copy(videos[0], os.path.join(workdir, "ptr_rollout.gif"))
    extras += ["A rollout of the selected PTR checkpoint:", "", "![PTR rollout](ptr_rollout.gif)",
               ""]
  report = os.path.join(workdir, REPORT_FILE)
  with open(report, "a", encoding="utf-8") as file:
    file.write("\n".join(["", *extras]))
  return report
