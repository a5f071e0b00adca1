"""The figures of a results table's report: success rates, training curves, learning curves
(success and selection score by checkpoint), selection score against success, and rollout
frames. Each reads the run records (run.json) and the files the
method-seeds wrote under <table workdir>/<method>/seed_<seed>/, and writes one PNG into the table
workdir; a figure with nothing to show writes no file and returns None.
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ptr_jax import metrics_writer
from ptr_jax.train import PHASES
from ptr_jax.workdirs import phase_workdir, seed_workdir

CHART_FILE = "report.png"
CURVES_FILE = "training.png"
SELECTION_PLOT_FILE = "selection_vs_success.png"
LEARNING_FILE = "learning_curves.png"
ROLLOUTS_FILE = "rollouts.png"
ROLLOUT_FRAMES = 10  # frames per method in rollouts.png, evenly spaced over the episode
# The training curves of the report: a CQL method's Q(s, a_data) and the share of its actor's
# deterministic action dimensions at the bounds (saturated tanh), and a BC method's loss.
CURVE_METRICS = (("train/q_data", "CQL: mean Q(s, a_data)"),
                 ("train/actor_at_bound", "CQL: actor's actions at the bounds (share)"),
                 ("train/actor_bc", "CQL: actor's ||tanh(mean) - a||^2 (as BC's loss)"),
                 ("train/bc_loss", "BC: loss"))


def plot_success_rates(rows: Sequence[dict], workdir: str, *, title: str) -> str:
  """<workdir>/report.png: a bar per row (`report.aggregate`) of its mean success rate with the
  95% t-interval over seeds, PTR in red. Returns the path."""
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
  path = os.path.join(workdir, CHART_FILE)
  figure.savefig(path, dpi=110)
  return path


def training_curves(workdir: str, records: Sequence[dict]) -> dict:
  """{metric: {method: (steps, values per seed)}} from the method-seeds' metrics.jsonl (both
  phases; fine-tuning steps continue the pre-training count), for the metrics of
  CURVE_METRICS that a method logs."""
  curves = {metric: {} for metric, _ in CURVE_METRICS}
  for record in records:
    run_dir = seed_workdir(workdir, record["method"], record["seed"])
    logged = []
    for phase in PHASES:
      path = os.path.join(phase_workdir(run_dir, phase), metrics_writer.JSONL_FILE)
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


def learning_curves(records: Sequence[dict]) -> dict[str, dict[str, np.ndarray]]:
  """{method: {"steps": (n,), "success": (seeds, n), "score": (seeds, n), "selected": (seeds,)}}
  from the every-checkpoint evaluations (eval.every_checkpoint) of each method's seeds, over the
  checkpoint steps all its seeds have (a resumed seed may have scored more)."""
  curves = {}
  for method, runs in selection_panels(records).items():
    measured = [run["selection_vs_success"] for run in runs]
    steps = sorted(set.intersection(*(set(m["steps"]) for m in measured)))
    if steps:
      curves[method] = dict(
          steps=np.asarray(steps),
          success=_at_steps(measured, "success_rates", steps),
          score=_at_steps(measured, "scores", steps),
          selected=np.asarray([run["step"] for run in runs]))
  return curves


def _at_steps(measured: Sequence[dict], key: str, steps: Sequence[int]) -> np.ndarray:
  """(seeds, len(steps)): each seed's `key` values at `steps`."""
  return np.asarray([[dict(zip(m["steps"], m[key]))[step] for step in steps]
                     for m in measured], float)


def plot_learning_curves(workdir: str, curves: dict[str, dict[str, np.ndarray]]) -> str | None:
  """<workdir>/learning_curves.png of `learning_curves`: success rate and selection score at
  every scored checkpoint against the checkpoint's step, a line per method (the mean over seeds,
  their range shaded), the selected checkpoints as ticks on the success axis; where a method
  plateaus. Selection scores of CQL and BC methods differ in scale, so the score panel has one
  per method. None (no file) when no run was evaluated at every checkpoint."""
  if not curves:
    return None
  figure = Figure(figsize=(3.4 * (1 + len(curves)) + 0.6, 3.4), constrained_layout=True)
  FigureCanvasAgg(figure)
  axes = figure.subplots(1, 1 + len(curves), squeeze=False)[0]
  for index, (method, curve) in enumerate(curves.items()):
    color = f"C{index}"
    for ax, key, scale in ((axes[0], "success", 100.0), (axes[1 + index], "score", 1.0)):
      values = scale * curve[key]
      ax.plot(curve["steps"], values.mean(axis=0), "o-", ms=3, lw=1.2, color=color,
              label=f"{method} ({len(values)} seeds)")
      ax.fill_between(curve["steps"], values.min(axis=0), values.max(axis=0), color=color,
                      alpha=0.2, lw=0)
    axes[0].plot(curve["selected"], np.zeros(len(curve["selected"])), "|", ms=12, color=color)
    axes[1 + index].set_title(f"{method}: selection score", fontsize=9)
  top = max(100 * curve["success"].max() for curve in curves.values())
  axes[0].set_ylim(-2, max(10.0, top + 5))
  axes[0].set_title("success rate (%); ticks: the selected checkpoints", fontsize=9)
  axes[0].legend(fontsize=7)
  for ax in axes:
    ax.set_xlabel("checkpoint step", fontsize=8)
    ax.tick_params(labelsize=7)
  path = os.path.join(workdir, LEARNING_FILE)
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


def gif_steps(path: str) -> tuple[np.ndarray, np.ndarray]:
  """(frames (n, H, W, 3) uint8, the index of the frame on screen at each control step (T,)) of
  a rollout GIF. The GIF writer merges identical consecutive frames into one of a longer duration
  (a policy that has stopped moving), so a frame's index is not its step: every duration is a
  multiple of one control step's, their greatest common divisor."""
  from PIL import Image, ImageSequence  # pylint: disable=import-outside-toplevel
  with Image.open(path) as gif:
    frames, durations = [], []
    for frame in ImageSequence.Iterator(gif):
      frames.append(np.asarray(frame.convert("RGB")))
      durations.append(int(frame.info.get("duration", 0)))
  durations = np.asarray(durations)
  repeats = durations // np.gcd.reduce(durations) if durations.all() else np.ones_like(durations)
  return np.stack(frames), np.repeat(np.arange(len(frames)), repeats)


def rollout_records(workdir: str, records: Sequence[dict]) -> dict[str, tuple[dict, str]]:
  """{method: (record, path)}: the first rollout GIF of each method's lowest seed that has one,
  and that seed's record. A record names its GIFs where they were written (maybe another
  machine): they are looked for under the method-seed's directory in `workdir` first."""
  found = {}
  for record in sorted(records, key=lambda record: record["seed"]):
    if record["method"] in found:
      continue
    videos = [video for task in record.get("tasks", ()) for video in task.get("video_paths", ())]
    if not videos:
      continue
    phase, _, name = videos[0].split(os.sep)[-3:]  # <phase>/videos/<name>
    local = os.path.join(seed_workdir(workdir, record["method"], record["seed"]), phase, "videos",
                         name)
    path = local if os.path.exists(local) else videos[0]
    if os.path.exists(path):
      found[record["method"]] = (record, path)
  return found


def rollout_frames(workdir: str, records: Sequence[dict],
                   num_frames: int = ROLLOUT_FRAMES) -> dict[str, tuple[np.ndarray, np.ndarray]]:
  """{method: (steps, frames)}: `num_frames` frames (uint8, (n, H, W, 3)) at evenly spaced
  control steps of each method's `rollout_records` GIF, and those steps. Methods without a GIF
  are left out."""
  return {method: _frames_at_steps(path, num_frames)
          for method, (_, path) in rollout_records(workdir, records).items()}


def _frames_at_steps(path: str, num_frames: int) -> tuple[np.ndarray, np.ndarray]:
  """(steps, frames): `num_frames` evenly spaced control steps of a rollout GIF, and the frames
  on screen at them."""
  frames, frame_of_step = gif_steps(path)
  num_steps = len(frame_of_step)
  steps = np.linspace(0, num_steps - 1, min(num_frames, num_steps)).round().astype(int)
  return steps, frames[frame_of_step[steps]]


def rollout_outcome(record: dict) -> str:
  """How the episode of a method's rollout GIF (its first task's first episode) ended:
  "solved at step N", "failed" ("failed: swapped" when it sorted the objects into each other's
  bins), or "" when the record has no episode records."""
  tasks = record.get("tasks") or [{}]
  episodes = tasks[0].get("episodes") or []
  if not episodes:
    return ""
  first = episodes[0]
  if first["success"]:
    return f"solved at step {first['success_step']}"
  return "failed: swapped" if first.get("swapped") else "failed"


def plot_rollouts(workdir: str, records: Sequence[dict]) -> str | None:
  """<workdir>/rollouts.png: a row of `rollout_frames` per method, labelled with the control
  steps and the episode's outcome. None (no file) when no run wrote a GIF."""
  found = rollout_records(workdir, records)
  if not found:
    return None
  rollouts = {method: _frames_at_steps(path, ROLLOUT_FRAMES) for method, (_, path) in found.items()}
  outcomes = {method: rollout_outcome(record) for method, (record, _) in found.items()}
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
    label = f"{method}\n{outcomes[method]}" if outcomes.get(method) else method
    ax.set_ylabel(label, fontsize=7, rotation=0, ha="right", va="center")
  path = os.path.join(workdir, ROLLOUTS_FILE)
  figure.savefig(path, dpi=110)
  return path
