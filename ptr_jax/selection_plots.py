"""The figures of checkpoint selection: Q against time on held-out trajectories per checkpoint
(the paper's Figs. 3/16), the held-out action MSE per checkpoint (BC selection), and a
checkpoint's actions against the demonstrated ones. Each writes one PNG and returns its path.
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ptr_jax.selection_measures import CheckpointScore

# Names of the bridge / WidowX action dimensions (7: delta xyz, delta rpy, gripper), for plots.
ACTION_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")


def plot_q_curves(scores: Sequence[CheckpointScore], path: str, *,
                  selected_step: int | None = None, max_checkpoints: int = 11) -> str:
  """PNG like the paper's Figs. 3/16: Q vs time step on each held-out trajectory, one panel per
  checkpoint (at most `max_checkpoints`, evenly spaced, the selected one always included), plus
  a last panel with the score of every checkpoint. Returns `path`."""
  if not scores:
    raise ValueError("plot_q_curves: no checkpoint scores")
  shown = list(np.unique(np.linspace(0, len(scores) - 1, min(max_checkpoints, len(scores)))
                         .round().astype(int)))
  selected = [i for i, score in enumerate(scores) if score.step == selected_step]
  if selected and selected[0] not in shown:
    shown = sorted(shown[:-1] + selected)
  columns = min(4, len(shown) + 1)
  rows = -(-(len(shown) + 1) // columns)
  figure = Figure(figsize=(3.2 * columns, 2.6 * rows), constrained_layout=True)
  FigureCanvasAgg(figure)
  axes = figure.subplots(rows, columns, squeeze=False).ravel()
  for ax, index in zip(axes, shown):
    score = scores[index]
    for curve in score.q_curves:
      ax.plot(np.arange(curve.shape[0]), curve, linewidth=1.2)
    marker = " (selected)" if score.step == selected_step else ""
    ax.set_title(f"step {score.step}: rho={score.score:.2f}{marker}", fontsize=9,
                 color="tab:red" if marker else "black")
    ax.set_xlabel("time step t", fontsize=8)
    ax.set_ylabel("min_i Q_i(s_t, a_t)", fontsize=8)
    ax.tick_params(labelsize=7)
  summary = axes[len(shown)]
  summary.plot([score.step for score in scores], [score.score for score in scores], "o-")
  summary.axhline(0.0, color="gray", linewidth=0.8)
  summary.set_ylim(-1.05, 1.05)
  summary.set_title("selection score per checkpoint", fontsize=9)
  summary.set_xlabel("step", fontsize=8)
  summary.set_ylabel("mean Spearman rho(Q, t)", fontsize=8)
  summary.tick_params(labelsize=7)
  for ax in axes[len(shown) + 1:]:
    ax.set_visible(False)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  figure.savefig(path, dpi=110)
  return path


def plot_action_mse(scores: Sequence[CheckpointScore], path: str, *,
                    selected_step: int | None = None) -> str:
  """PNG of the held-out action MSE of every checkpoint (what BC checkpoints are selected by,
  the lowest wins), the selected one ringed. Returns `path`."""
  if not scores:
    raise ValueError("plot_action_mse: no checkpoint scores")
  figure = Figure(figsize=(4.6, 3.2), constrained_layout=True)
  FigureCanvasAgg(figure)
  ax = figure.subplots()
  ax.plot([score.step for score in scores], [score.action_mse for score in scores], "o-")
  for score in scores:
    if score.step == selected_step:
      ax.plot([score.step], [score.action_mse], "o", markersize=12, markerfacecolor="none",
              markeredgecolor="tab:red", label=f"selected: step {score.step}")
      ax.legend(fontsize=8)
  ax.set_xlabel("step", fontsize=8)
  ax.set_ylabel("held-out action MSE (normalised)", fontsize=8)
  ax.set_title("BC checkpoint selection: action MSE on held-out target demos", fontsize=9)
  ax.tick_params(labelsize=7)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  figure.savefig(path, dpi=110)
  return path


def plot_actions(score: CheckpointScore, demo_actions: Sequence[np.ndarray], path: str, *,
                 max_trajectories: int = 2) -> str:
  """PNG of a checkpoint's deterministic actions against the demonstrated ones along the first
  `max_trajectories` held-out trajectories, one panel per action dimension: where the policy
  departs from the demos (a grasp not commanded, a descent not made). Returns `path`."""
  if not score.actions:
    raise ValueError("plot_actions: the score holds no actions (score_checkpoints records them)")
  shown = list(zip(score.actions, demo_actions))[:max_trajectories]
  action_dim = shown[0][0].shape[-1]
  names = ACTION_NAMES if action_dim == len(ACTION_NAMES) else [f"dim {i}"
                                                               for i in range(action_dim)]
  figure = Figure(figsize=(2.4 * action_dim, 2.4), constrained_layout=True)
  FigureCanvasAgg(figure)
  for dim, ax in enumerate(figure.subplots(1, action_dim, squeeze=False)[0]):
    for index, (policy, demo) in enumerate(shown):
      color = f"C{index}"
      ax.plot(demo[:, dim], color=color, ls="--", lw=1.0,
              label=f"demo {index}" if dim == 0 else None)
      ax.plot(policy[:, dim], color=color, lw=1.2, label=f"policy {index}" if dim == 0 else None)
    ax.set_ylim(-1.1, 1.1)
    ax.set_title(names[dim], fontsize=9)
    ax.set_xlabel("time step t", fontsize=8)
    ax.tick_params(labelsize=7)
  figure.axes[0].legend(fontsize=6)
  figure.suptitle(f"step {score.step}: deterministic actions (solid) and demos (dashed), "
                  "normalised", fontsize=9)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  figure.savefig(path, dpi=110)
  return path
