"""What checkpoint selection measures on held-out trajectories: rank correlations, the Q-rank
selection score, and a checkpoint's per-step measures (Q at the demonstrated, the actor's and the
gripper-flipped actions, dQ/da, the deterministic actions) with the critic shares drawn from them.

    q = selection_measures.q_curves(state, trajectories, agent_config=config)  # (T_i,) each
    score, per_trajectory = selection_measures.selection_score(q)

The measures run jitted over fixed-size chunks of the trajectories (`Heldout`), so they compile
once per agent config whatever the trajectory lengths.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from ptr_jax import agents, compatibility
from ptr_jax.agents import cql
from ptr_jax.agents.common import AgentState
from ptr_jax.types import Batch

# A CQL checkpoint's critic measures on the held-out demos (`critic_shares`, CheckpointScore).
CRITIC_SHARES = ("critic_prefers_demo", "critic_prefers_demo_gripper",
                 "critic_prefers_demo_gripper_approach", "critic_pulls_to_demo")
# The held-out measures that need a critic (`heldout_measures`).
Q_MEASURES = ("q", "q_actor", "q_flipped", "q_grad")


def _sequences(name: str, x, y) -> tuple[np.ndarray, np.ndarray]:
  x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
  if x.shape != y.shape or x.ndim != 1:
    raise ValueError(f"{name}: expected two (T,) sequences, got {x.shape} and {y.shape}")
  return x, y


def _varies(x: np.ndarray, y: np.ndarray) -> bool:
  """Whether a correlation is defined: T >= 2 and neither sequence constant (scipy returns NaN
  with a warning there; a flat Q curve is no evidence of progress, so it scores 0)."""
  return x.shape[0] >= 2 and np.ptp(x) > 0 and np.ptp(y) > 0


def pearson(x, y) -> float:
  """Pearson's r of two (T,) sequences; 0 when either is constant or T < 2."""
  x, y = _sequences("pearson", x, y)
  return float(stats.pearsonr(x, y).statistic) if _varies(x, y) else 0.0


def spearman(x, y) -> float:
  """Spearman's rank correlation of two (T,) sequences (Pearson's r of their ranks, ties at
  their mean rank); 0 when either is constant or T < 2.

  Raises ValueError for sequences of different lengths or with NaN/Inf values.
  """
  x, y = _sequences("spearman", x, y)
  if not (np.isfinite(x).all() and np.isfinite(y).all()):
    raise ValueError("spearman: the sequences contain NaN or Inf")
  return float(stats.spearmanr(x, y).statistic) if _varies(x, y) else 0.0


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
  early, the actor does not follow its critic on the approach (`experiments/probes/gripper_q.py`
  looks at Q along the gripper command there); None if no demo has such a step.
  critic_pulls_to_demo (CQL only): the fraction of held-out steps at which the critic's gradient
  dQ/da at the actor's action points toward the demonstrated action (a positive inner product
  with a_demo - a_actor), i.e. where a small step of the actor's update moves it toward the
  demo. Low while the critic prefers the demo, the actor's update does not lead it to what its
  critic ranks first (for instance across a dip in Q between the two). actions: each
  trajectory's deterministic policy actions (T_i, A), for plots (not written to JSON)."""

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
  config = compatibility.config_from_json(json.loads(config_json))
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
class Heldout:
  """Held-out trajectories as fixed chunks of `chunk_size` rows on the device (the last one
  padded), so the measures compile once whatever the trajectory lengths and every checkpoint
  reuses one host-to-device copy; lengths: each trajectory's T_i."""

  chunks: list[tuple[jax.Array, ...]]
  lengths: list[int]

  @classmethod
  def put(cls, trajectories: Sequence[Batch], chunk_size: int = 256) -> "Heldout":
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
  return Heldout.put(trajectories, chunk_size).measure(state, agent_config, tuple(measures))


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
  return [squared_errors(predicted, trajectory).mean(axis=-1)
          for predicted, trajectory in zip(actions["action"], trajectories)]


def squared_errors(predicted: np.ndarray, trajectory: Batch) -> np.ndarray:
  """(T, A) squared errors of a trajectory's predicted actions against its demonstrated ones."""
  return (predicted - trajectory.actions) ** 2
