"""Checkpoint selection from Q-values on held-out target trajectories (paper Sec. 4.2, App. F).

The paper picks a fine-tuning checkpoint by eye: on held-out demonstrations of the target task,
a good critic's Q(s_t, a_t) rises over the trajectory towards the rewarded end (Figs. 3, 16, 18),
while an overfit or collapsed critic gives flat or falling curves. We turn that into a number:

    score(checkpoint) = mean over held-out trajectories of Spearman's rho(Q(s_t, a_t), t)

with Q the minimum over the critic ensemble (the conservative value the actor and the backup
use), no augmentation, and the demonstrated actions. Why this metric:
  - it measures exactly the property the paper looks for, "Q increases with t", and nothing
    else: rho = 1 for any strictly rising curve, -1 for a falling one, ~0 for flat noise;
  - it depends on ranks only, so it is invariant to the scale and offset of Q, which drift by
    orders of magnitude during training and across CQL alphas: scores of different
    checkpoints, seeds and configs are comparable;
  - ranks are robust to a few outlier steps (a spike at a grasp), unlike a fitted slope;
  - it is bounded in [-1, 1] and averaged per trajectory, so long and short demos weigh the
    same. A constant curve (a collapsed critic) scores 0: no evidence of progress.
Alternatives considered: Kendall's tau (same ordering information, noisier for short
trajectories), the normalised slope of a linear fit or Q_end - Q_start (scale-dependent and
dominated by the terminal reward spike), and TD error on held-out data (low for a critic that
fits the data yet ranks states wrongly). `spearman` is also what relates the score to simulated
success across checkpoints.

BC agents have no critic. As the paper selects its BC checkpoints (App. D, following Ebert et
al. and Emmons et al.), they are scored by the mean squared error of the deterministic policy's
actions against the demonstrated ones on the same held-out trajectories (normalised [-1, 1]
actions, mean over steps and action dimensions, then over trajectories), negated so that a
higher score is better for every agent: score(checkpoint) = -MSE. That held-out action MSE is
also recorded for CQL checkpoints, where it is a diagnostic of the actor, not the criterion.
`config.selection.bc_metric = "last"` selects a BC run's last checkpoint instead.

    trajectories = heldout.trajectories()
    scores = selection.score_checkpoints(finetune_workdir, trajectories)
    best = selection.select_best(scores)
    selection.plot_q_curves(scores, "q_curves.png", selected_step=best.step)
    selection.plot_actions(best, [t.actions for t in trajectories], "actions.png")
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import tqdm
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ptr_jax import agents, checkpoints
from ptr_jax.agents import cql
from ptr_jax.agents.common import AgentState
from ptr_jax.data.vocab import TaskVocabulary
from ptr_jax.types import Batch

SELECTION_FILE = "selection.json"
PLOT_FILE = "q_curves.png"
MSE_PLOT_FILE = "action_mse.png"
ACTIONS_PLOT_FILE = "actions.png"
# Names of the bridge / WidowX action dimensions (7: delta xyz, delta rpy, gripper), for plots.
ACTION_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
METRICS = {"cql": "mean Spearman rho(min_i Q_i(s_t, a_t), t) over held-out trajectories",
           "bc": "minus the mean squared error of the deterministic policy's normalised actions "
                 "on held-out trajectories"}
BC_METRICS = ("heldout_action_mse", "last")
# The selected checkpoint's held-out measures that selection.json records as selected_<name>.
# A CQL checkpoint's critic measures on the held-out demos (`critic_shares`, CheckpointScore).
CRITIC_SHARES = ("critic_prefers_demo", "critic_prefers_demo_gripper",
                 "critic_prefers_demo_gripper_approach", "critic_pulls_to_demo")
SELECTED_MEASURES = ("action_mse", "action_mse_per_dim") + CRITIC_SHARES
# The held-out measures that need a critic (`heldout_measures`).
Q_MEASURES = ("q", "q_actor", "q_flipped", "q_grad")


def ranks(values: np.ndarray) -> np.ndarray:
  """(T,) values -> (T,) float ranks 0..T-1; tied values share their mean rank."""
  values = np.asarray(values, np.float64)
  order = np.argsort(values, kind="stable")
  sorted_values = values[order]
  result = np.empty(values.shape[0], np.float64)
  # Runs of equal values: each run [start, stop) gets the mean of its positions.
  boundaries = np.flatnonzero(np.diff(sorted_values) != 0) + 1
  for start, stop in zip(np.r_[0, boundaries], np.r_[boundaries, values.shape[0]]):
    result[order[start:stop]] = 0.5 * (start + stop - 1)
  return result


def pearson(x, y) -> float:
  """Pearson's r of two (T,) sequences; 0 when either is constant or T < 2."""
  x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
  if x.shape != y.shape or x.ndim != 1:
    raise ValueError(f"pearson: expected two (T,) sequences, got {x.shape} and {y.shape}")
  x, y = x - x.mean(), y - y.mean()
  denominator = np.sqrt((x * x).sum() * (y * y).sum())
  return float((x * y).sum() / denominator) if denominator > 0 else 0.0


def spearman(x: np.ndarray, y: np.ndarray) -> float:
  """Spearman's rank correlation of two (T,) sequences (Pearson's r of their ranks); 0 when
  either is constant or T < 2.

  Raises ValueError for sequences of different lengths or with NaN/Inf values.
  """
  x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
  if x.shape != y.shape or x.ndim != 1:
    raise ValueError(f"spearman: expected two (T,) sequences, got {x.shape} and {y.shape}")
  if not (np.isfinite(x).all() and np.isfinite(y).all()):
    raise ValueError("spearman: the sequences contain NaN or Inf")
  if x.shape[0] < 2:
    return 0.0
  return pearson(ranks(x), ranks(y))


def trajectory_score(q_values: np.ndarray) -> float:
  """Spearman's rho between a trajectory's Q-values (T,) and its time steps 0..T-1."""
  q_values = np.asarray(q_values)
  return spearman(q_values, np.arange(q_values.shape[0]))


def selection_score(q_curves: Sequence[np.ndarray]) -> tuple[float, list[float]]:
  """(mean over trajectories, per-trajectory scores) for Q curves of shape (T_i,)."""
  if not q_curves:
    raise ValueError("selection_score: no held-out trajectories")
  per_trajectory = [trajectory_score(curve) for curve in q_curves]
  return float(np.mean(per_trajectory)), per_trajectory


@dataclasses.dataclass
class CheckpointScore:
  """step: the checkpoint; score: the selection score (CQL: mean rho, BC: -MSE); per_trajectory:
  each trajectory's score; q_curves: each trajectory's Q-values (T_i,), min over the ensemble
  (empty for BC); action_mse: the held-out action MSE (mean over trajectories);
  critic_prefers_demo (CQL only): the fraction of held-out steps at which the critic values the
  demonstrated action above the actor's deterministic one, Q(s, a_demo) > Q(s, a_actor). High
  with a poor action MSE, the actor is not reaching what its critic ranks first; low, the critic
  itself ranks the actor's actions above the demonstrations'. action_mse_per_dim: the held-out
  MSE of each action dimension (mean over trajectories; their mean is action_mse), which tells
  the arm's error from the gripper's (WidowX's last dimension, a +-1 command).
  critic_prefers_demo_gripper (CQL only): the fraction of held-out steps at which the critic
  values the demonstrated action above the same action with its gripper command flipped
  (`flip_gripper`): whether the critic knows when to open and close. High while the actor's
  gripper MSE is poor, the actor does not follow its critic there.
  critic_prefers_demo_gripper_approach (CQL only): the same share over the steps of each demo's
  approach, before its first close command (`approach_steps`): high while the actor closes
  early, the actor does not follow its critic on the approach (`benchmarks/gripper_q.py` looks
  at Q along the gripper command there); None if no demo has such a step. critic_pulls_to_demo (CQL
  only): the fraction of held-out steps at which the critic's gradient dQ/da at the actor's
  action points toward the demonstrated action (a positive inner product with a_demo -
  a_actor), i.e. where a small step of the actor's update moves it toward the demo. Low while
  the critic prefers the demo, the actor's update does not lead it to what its critic ranks
  first (for instance across a dip in Q between the two). actions: each trajectory's
  deterministic policy actions (T_i, A), for plots (not written to JSON)."""

  step: int
  score: float
  per_trajectory: list[float]
  q_curves: list[np.ndarray]
  action_mse: float | None = None
  critic_prefers_demo: float | None = None
  action_mse_per_dim: list[float] | None = None
  actions: list[np.ndarray] | None = dataclasses.field(default=None, repr=False)
  critic_prefers_demo_gripper: float | None = None
  critic_pulls_to_demo: float | None = None
  critic_prefers_demo_gripper_approach: float | None = None

  def to_json(self) -> dict:
    return {"step": self.step, "score": self.score, "per_trajectory": self.per_trajectory,
            "q_curves": [curve.tolist() for curve in self.q_curves],
            "action_mse": self.action_mse, "action_mse_per_dim": self.action_mse_per_dim,
            **{name: getattr(self, name) for name in CRITIC_SHARES}}


@functools.lru_cache(maxsize=None)
def _compiled_measures(config_json: str, measures: tuple[str, ...]):
  """jit of (state, images, states, tasks, actions) -> {measure: per-step values} for the
  `measures` asked: "q", the ensemble minimum of Q(s, a), (B,); "action", the deterministic
  policy's action, (B, A); "q_actor", the ensemble minimum of Q at that action, (B,);
  "q_flipped", that of Q at the demonstrated action with its gripper flipped, (B,); "q_grad",
  the gradient of the ensemble minimum of Q with respect to the action at the policy's action,
  (B, A). "q_actor" and "q_flipped" bring "q" with them, "q_grad" both "q" and "q_actor"."""
  config = checkpoints.config_from_json(json.loads(config_json))
  sample_actions = agents.get_agent(config.kind).sample_actions

  def fn(state, images, states, tasks, actions):
    values = {}
    if {"action", "q_actor", "q_grad"} & set(measures):
      predicted = sample_actions(state, images, states, tasks, config=config)
      if "action" in measures:
        values["action"] = predicted
    if not set(Q_MEASURES) & set(measures):
      return values
    scored = {"q": actions}
    if {"q_actor", "q_grad"} & set(measures):
      scored["q_actor"] = predicted
    if "q_flipped" in measures:
      scored["q_flipped"] = flip_gripper(actions)

    def min_q(actor_actions):  # every action set on one encoding of the images
      sets = {**scored, "q_actor": actor_actions} if "q_actor" in scored else scored
      q = dict(zip(sets, cql.q_values(state, images, states, tasks, jnp.stack(list(sets.values())),
                                      config=config).min(axis=0)))
      return q.get("q_actor", q["q"]).sum(), q

    if "q_grad" in measures:  # where the actor's update pulls it (losses.actor_loss's min Q)
      values["q_grad"], q = jax.grad(min_q, has_aux=True)(predicted)
    else:
      q = min_q(scored.get("q_actor"))[1]
    values.update(q)
    return values
  return jax.jit(fn)


def flip_gripper(actions: jax.Array) -> jax.Array:
  """The normalised actions with the last dimension, the WidowX gripper's command (-1 closed,
  +1 open), negated: the opposite command."""
  return actions.at[..., -1].multiply(-1.0)


@dataclasses.dataclass
class _Heldout:
  """Held-out trajectories as fixed chunks of `chunk_size` rows on the device (the last one
  padded), so the measures compile once whatever the trajectory lengths and every checkpoint
  reuses one host-to-device copy; lengths: each trajectory's T_i."""

  chunks: list[tuple[jax.Array, ...]]
  lengths: list[int]

  @classmethod
  def put(cls, trajectories: Sequence[Batch], chunk_size: int = 256) -> "_Heldout":
    if not trajectories:
      raise ValueError("checkpoint selection: no held-out trajectories")
    fields = [np.concatenate([getattr(trajectory, name) for trajectory in trajectories])
              for name in ("images", "states", "tasks", "actions")]
    total = fields[0].shape[0]
    padded = -(-total // chunk_size) * chunk_size
    fields = [np.concatenate([field, np.repeat(field[-1:], padded - total, axis=0)])
              for field in fields]
    chunks = [tuple(jax.device_put(field[start:start + chunk_size]) for field in fields)
              for start in range(0, padded, chunk_size)]
    return cls(chunks, [trajectory.rewards.shape[0] for trajectory in trajectories])

  def measure(self, state: AgentState, agent_config,
              measures: tuple[str, ...]) -> dict[str, list[np.ndarray]]:
    """{measure: (T_i, ...) arrays, one per trajectory} of `state`."""
    fn = _compiled_measures(agent_config.to_json_best_effort(sort_keys=True), measures)
    values = jax.device_get([fn(state, *chunk) for chunk in self.chunks])
    split_at = np.cumsum(self.lengths)[:-1]
    return {name: np.split(np.concatenate([chunk[name] for chunk in values])[:sum(self.lengths)],
                           split_at) for name in measures}


def heldout_measures(state: AgentState, trajectories: Sequence[Batch], *, agent_config,
                     measures: tuple[str, ...], chunk_size: int = 256) -> dict[str, list]:
  """{measure: one (T_i, ...) array per trajectory} of an agent state: "q", the ensemble minimum
  of Q(s_t, a_t) at the demonstrated actions; "action", the deterministic policy's actions;
  "q_actor", the ensemble minimum of Q at those actions; "q_flipped", that at the demonstrated
  actions with their gripper flipped (`flip_gripper`); "q_grad", dQ/da at the policy's
  actions."""
  if agent_config.kind != "cql" and set(Q_MEASURES) & set(measures):
    raise ValueError(f"measuring {measures} needs a critic; a {agent_config.kind!r} agent has "
                     "none (BC checkpoints are scored by their held-out action MSE, "
                     "`action_errors`)")
  return _Heldout.put(trajectories, chunk_size).measure(state, agent_config, tuple(measures))


def critic_prefers_demo(q: Sequence[np.ndarray], q_other: Sequence[np.ndarray]) -> float:
  """The fraction of held-out steps at which Q(s, a_demo) > Q(s, a_other), the other action
  being the actor's or the flipped gripper's (CheckpointScore)."""
  return float(np.mean(np.concatenate(q) > np.concatenate(q_other)))


def approach_steps(demo_actions: Sequence[np.ndarray]) -> list[np.ndarray]:
  """Per trajectory, a (T_i,) mask of the steps before its first close command (normalised
  gripper, the last dimension, below 0): the approach with the gripper open; all steps of a
  trajectory that never closes."""
  masks = []
  for actions in demo_actions:
    closed = np.asarray(actions)[:, -1] < 0
    first_close = int(np.argmax(closed)) if closed.any() else len(closed)
    masks.append(np.arange(len(closed)) < first_close)
  return masks


def critic_pulls_to_demo(q_grad: Sequence[np.ndarray], actions: Sequence[np.ndarray],
                         demo_actions: Sequence[np.ndarray]) -> float:
  """The fraction of held-out steps at which <dQ/da(s, a_actor), a_demo - a_actor> > 0: the
  critic's gradient at the actor's action points toward the demonstrated one
  (CheckpointScore). Each argument: one (T_i, A) array per trajectory."""
  gradients, actions = np.concatenate(q_grad), np.concatenate(actions)
  return float(np.mean(np.sum(gradients * (np.concatenate(demo_actions) - actions), axis=-1)
                       > 0))


def critic_shares(measured: dict[str, list], demo_actions: Sequence[np.ndarray]) -> dict:
  """The CRITIC_SHARES of `heldout_measures` taken with "action" and Q_MEASURES, for
  trajectories with those demonstrated actions (one (T_i, A) array each)."""
  approach = approach_steps(demo_actions)
  on_approach = lambda values: [v[mask] for v, mask in zip(values, approach)]
  return {"critic_prefers_demo": critic_prefers_demo(measured["q"], measured["q_actor"]),
          "critic_prefers_demo_gripper": critic_prefers_demo(measured["q"], measured["q_flipped"]),
          "critic_prefers_demo_gripper_approach": (
              critic_prefers_demo(on_approach(measured["q"]), on_approach(measured["q_flipped"]))
              if any(mask.any() for mask in approach) else None),
          "critic_pulls_to_demo": critic_pulls_to_demo(measured["q_grad"], measured["action"],
                                                       demo_actions)}


def q_curves(state: AgentState, trajectories: Sequence[Batch], *, agent_config,
             chunk_size: int = 256) -> list[np.ndarray]:
  """min over the ensemble of Q(s_t, a_t) for every step of every trajectory: (T_i,) arrays."""
  return heldout_measures(state, trajectories, agent_config=agent_config, measures=("q",),
                          chunk_size=chunk_size)["q"]


def action_errors(state: AgentState, trajectories: Sequence[Batch], *, agent_config,
                  chunk_size: int = 256) -> list[np.ndarray]:
  """The deterministic policy's squared action error, mean over the action dimensions, at every
  step of every trajectory: (T_i,) arrays, in the normalised [-1, 1] action space."""
  actions = heldout_measures(state, trajectories, agent_config=agent_config,
                             measures=("action",), chunk_size=chunk_size)
  return [_squared_errors(predicted, trajectory).mean(axis=-1)
          for predicted, trajectory in zip(actions["action"], trajectories)]


def _squared_errors(predicted: np.ndarray, trajectory: Batch) -> np.ndarray:
  """(T, A) squared errors of a trajectory's predicted actions against its demonstrated ones."""
  return (predicted - trajectory.actions) ** 2


def score_checkpoints(workdir: str, trajectories: Sequence[Batch], *,
                      steps: Sequence[int] | None = None,
                      progress: bool = False) -> list[CheckpointScore]:
  """The selection score of every checkpoint in `workdir` (or of `steps`), ascending steps:
  the Q-rank score for CQL checkpoints, minus the held-out action MSE for BC ones.

  trajectories: held-out target episodes, each a Batch of its T steps in time order
  (`InMemoryDataset.trajectories()`), with one-hot tasks of the checkpoint's vocabulary size.
  progress: a progress bar over the checkpoints.
  """
  steps = list(steps) if steps is not None else checkpoints.all_steps(workdir)
  if not steps:
    raise FileNotFoundError(f"no checkpoint to score in {checkpoints.checkpoint_dir(workdir)}")
  metadata = checkpoints.restore_metadata(workdir, steps[0])
  agent_config = checkpoints.stored_agent_config(metadata)
  vocab_size = len(metadata["vocab"]["names"])
  if trajectories and trajectories[0].tasks.shape[-1] != vocab_size:
    raise ValueError(f"held-out trajectories have {trajectories[0].tasks.shape[-1]}-way one-hot "
                     f"tasks, the checkpoints a vocabulary of {vocab_size}")
  template = checkpoints.abstract_state(agent_config, vocab_size=vocab_size,
                                        image_size=int(metadata["image_size"]))
  heldout = _Heldout.put(trajectories)
  measures = ("action",) + (Q_MEASURES if agent_config.kind == "cql" else ())
  scores = []
  for step in tqdm.tqdm(sorted(steps), desc="score checkpoints", disable=not progress,
                        dynamic_ncols=True):
    state, _, _ = checkpoints.restore(workdir, template, step=step)
    measured = heldout.measure(state, agent_config, measures)
    trajectory_dims = [_squared_errors(predicted, trajectory).mean(axis=0)  # (A,) each
                       for predicted, trajectory in zip(measured["action"], trajectories)]
    errors = [float(dims.mean()) for dims in trajectory_dims]
    action_mse = float(np.mean(errors))
    per_dim = np.mean(trajectory_dims, axis=0).tolist()
    if agent_config.kind == "cql":
      score, per_trajectory = selection_score(measured["q"])
      scores.append(CheckpointScore(
          step, score, per_trajectory, measured["q"], action_mse, action_mse_per_dim=per_dim,
          actions=measured["action"],
          **critic_shares(measured, [t.actions for t in trajectories])))
    else:
      scores.append(CheckpointScore(step, -action_mse, [-error for error in errors], [],
                                    action_mse, action_mse_per_dim=per_dim,
                                    actions=measured["action"]))
  return scores


def select_best(scores: Sequence[CheckpointScore]) -> CheckpointScore:
  """The highest score; ties go to the later checkpoint (more training on the same evidence)."""
  if not scores:
    raise ValueError("select_best: no checkpoint scores")
  return max(scores, key=lambda score: (score.score, score.step))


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


def write_selection(out_dir: str, scores: Sequence[CheckpointScore], best: CheckpointScore,
                    *, kind: str = "cql",
                    demo_actions: Sequence[np.ndarray] | None = None) -> dict:
  """Writes <out_dir>/selection.json (every score, the selected step and its held-out action
  MSE) and the plot (CQL, `kind` "cql": q_curves.png; BC: action_mse.png), and with the
  held-out trajectories' `demo_actions` actions.png, the selected checkpoint's actions against
  them (`plot_actions`); returns the JSON record."""
  if kind not in METRICS:
    raise ValueError(f"write_selection: unknown agent kind {kind!r}; expected one of "
                     f"{sorted(METRICS)}")
  record = {"metric": METRICS[kind], "selected_step": best.step, "selected_score": best.score,
            **{f"selected_{name}": getattr(best, name) for name in SELECTED_MEASURES},
            "checkpoints": [score.to_json() for score in scores]}
  os.makedirs(out_dir, exist_ok=True)
  with open(os.path.join(out_dir, SELECTION_FILE), "w", encoding="utf-8") as file:
    json.dump(record, file, indent=1)
  if kind == "cql":
    plot_q_curves(scores, os.path.join(out_dir, PLOT_FILE), selected_step=best.step)
  else:
    plot_action_mse(scores, os.path.join(out_dir, MSE_PLOT_FILE), selected_step=best.step)
  if demo_actions is not None:
    plot_actions(best, demo_actions, os.path.join(out_dir, ACTIONS_PLOT_FILE))
  return record


def heldout_trajectories(config, vocab: TaskVocabulary) -> list[Batch]:
  """The held-out target episodes that `config.data` names, each a Batch of its steps in time
  order with one-hot tasks of `vocab` (a checkpoint's vocabulary); ValueError if it names
  none."""
  from ptr_jax import train  # pylint: disable=import-outside-toplevel
  _, _, heldout = train.load_datasets(config.data, include_prior=False)
  if heldout is None:
    raise ValueError("checkpoint selection needs held-out target episodes: set "
                     "config.data.heldout_path or config.data.heldout_fraction > 0"
                     + ("" if config.agent.kind == "cql" else
                        " (or config.selection.bc_metric='last' for the last checkpoint)"))
  return train.with_vocabulary(heldout, vocab).trajectories()


def run(config, workdir: str, *, progress: bool = True) -> dict:
  """What `launch.select_checkpoint` calls: score every checkpoint of the experiment's last
  phase (<workdir>/finetune if it exists, else <workdir>/pretrain) on the held-out target
  episodes the config names, write selection.json and its plot beside the checkpoints and
  return the record. CQL checkpoints are scored by their Q curves, BC ones by their held-out
  action MSE; with config.selection.bc_metric "last" a BC run's last checkpoint is selected,
  unscored."""
  from ptr_jax import train  # pylint: disable=import-outside-toplevel
  phase_dir = train.last_phase_workdir(workdir)
  steps = checkpoints.all_steps(phase_dir)
  if not steps:
    raise FileNotFoundError(f"no checkpoints under {workdir}/finetune or {workdir}/pretrain")
  kind = config.agent.kind
  bc_metric = config.get("selection", {}).get("bc_metric", BC_METRICS[0])
  if bc_metric not in BC_METRICS:
    raise ValueError(f"config.selection.bc_metric is {bc_metric!r}; expected one of "
                     f"{list(BC_METRICS)}")
  if kind != "cql" and bc_metric == "last":
    record = {"metric": None, "selected_step": steps[-1], "selected_score": None,
              **dict.fromkeys(f"selected_{name}" for name in SELECTED_MEASURES),
              "checkpoints": [],
              "reason": "config.selection.bc_metric is 'last'"}
    with open(os.path.join(phase_dir, SELECTION_FILE), "w", encoding="utf-8") as file:
      json.dump(record, file, indent=1)
    return record
  vocab = TaskVocabulary.from_dict(checkpoints.restore_metadata(phase_dir, steps[-1])["vocab"])
  trajectories = heldout_trajectories(config, vocab)
  scores = score_checkpoints(phase_dir, trajectories, steps=steps, progress=progress)
  return write_selection(phase_dir, scores, select_best(scores), kind=kind,
                         demo_actions=[trajectory.actions for trajectory in trajectories])
