r"""Q along the gripper command, and along the segment from the actor's action to the demo's, on
the held-out demos: is there a valley that the actor's gradient ascent cannot cross, and when
does the critic's gripper preference switch?

For each run's selected checkpoint (selection.json, else the latest), with the critic's ensemble
minimum Q(s, a):
- at each step of the held-out demos' approach (before their first close,
  `selection_measures.approach_steps`), Q with a's gripper command (the last, normalised
  dimension) set to each of 9 evenly spaced values from -1 (closed) to +1 (open), a being the
  actor's deterministic action or the demo's; prints the mean over those steps of Q(g) - Q(-1),
  and the share of steps at which Q rises monotonically from -1 to +1;
- at each held-out step (and on the approach alone), Q at a = (1 - l) a_actor + l a_demo for 9
  evenly spaced l from 0 (the actor's action) to 1 (the demo's); prints the mean of Q(l) - Q(0),
  the share of steps where the critic prefers the demo's action (Q(1) > Q(0)) and, of those, the
  share where Q rises monotonically along the segment (which dQ/da could climb) and the mean
  depth of the dip below Q(0) on the way; each also with the actor's gripper command replaced by
  the demo's, so that only the arm moves;
- along each held-out demo, the gripper command of the actor and the critic's choice between
  closed and open at the actor's arm action, a still arm (0), the demo's, and the demo's arm
  action of 7 steps earlier and later on the same frame: by how many steps each runs ahead of
  the demo's command (`gripper_lead`).

  python -m experiments.probes.gripper_q runs/table/ptr/seed_0/finetune [more phase dirs]
      [--demos=D] [--step=N]

--demos: whose demos, with their own task ids: "heldout" (the default, the held-out target
demos), "target" (the target demos the run trains on) or "prior" (every 60th prior episode, at
most 20). --step: that checkpoint of each phase dir instead of the selected one.
"""

from __future__ import annotations

import itertools
import sys

import numpy as np


def with_gripper(actions, commands) -> np.ndarray:
  """(B, A) actions -> (len(commands), B, A): the actions with their gripper command (the last
  dimension: -1 closed, +1 open, the data's only values) set to each of `commands`."""
  actions = np.asarray(actions)
  swept = np.repeat(actions[None], len(commands), axis=0)
  swept[..., -1] = np.asarray(commands, actions.dtype)[:, None]
  return swept


def actor_actions(state, agent_config, trajectories) -> list[np.ndarray]:
  """The actor's deterministic (T, A) actions along each trajectory."""
  from ptr_jax.agents import cql

  return [np.asarray(cql.sample_actions(state, t.images, t.states, t.tasks, config=agent_config))
          for t in trajectories]


def _steps(state, agent_config, trajectories, *, approach: bool, actors=None):
  """Per held-out trajectory (approach: only its steps before the demo's first close; skipped if
  none): (images, states, tasks, the actor's deterministic actions, the demo's actions);
  `actors`: actor_actions' result if already computed."""
  from ptr_jax import selection_measures

  actors = actor_actions(state, agent_config, trajectories) if actors is None else actors
  demo_actions = [t.actions for t in trajectories]
  masks = (selection_measures.approach_steps(demo_actions) if approach
           else [np.ones(len(a), bool) for a in demo_actions])
  for trajectory, actor, mask in zip(trajectories, actors, masks):
    index = np.nonzero(mask)[0]
    if not len(index):
      continue
    yield (trajectory.images[index], trajectory.states[index], trajectory.tasks[index],
           actor[index], np.asarray(trajectory.actions[index]))


def _min_q(state, agent_config, images, states, tasks, actions) -> np.ndarray:
  """(B, S) ensemble-minimum Q of S action sets (S, B, A), from one encoding of the images."""
  from ptr_jax.agents import cql

  q = cql.q_values(state, images, states, tasks, actions, config=agent_config)
  return np.asarray(q).min(axis=0).T


def _sweep(state, agent_config, trajectories, actions_along, *, approach: bool,
           actors=None) -> np.ndarray:
  """(steps, S) min-ensemble Q over the held-out steps, `actions_along(actor, demo)` giving the
  (S, B, A) actions scored at a trajectory's B steps."""
  return np.concatenate([_min_q(state, agent_config, images, states, tasks,
                                actions_along(actor, demo))
                         for images, states, tasks, actor, demo in
                         _steps(state, agent_config, trajectories, approach=approach,
                                actors=actors)])


def gripper_commands(state, agent_config, trajectories, arm_shift: int = 7,
                     actors=None) -> dict:
  """Per held-out trajectory, (T,) booleans "open" at every step: the demo's command, the actor's,
  and the critic's choice between closed and open at the actor's arm action, at a still arm (all
  arm dimensions 0), at the demo's, and at the demo's arm action of `arm_shift` steps earlier
  and later (clipped to the trajectory), always with the frame of step t: does the critic read
  the gripper's phase off the image or off the arm action?"""
  arms = {"the actor's arm": "actor", "a still arm": "still", "the demo's arm": 0,
          f"the demo's arm of t - {arm_shift}": -arm_shift,
          f"the demo's arm of t + {arm_shift}": arm_shift}
  commands = {"demo": [], "actor": [], **{f"critic at {name}": [] for name in arms}}
  for images, states, tasks, actor, demo in _steps(state, agent_config, trajectories,
                                                   approach=False, actors=actors):
    steps = np.arange(len(demo))
    bases = [actor if shift == "actor" else np.zeros_like(demo) if shift == "still"
             else demo[np.clip(steps + shift, 0, len(demo) - 1)] for shift in arms.values()]
    q = _min_q(state, agent_config, images, states, tasks,
               np.concatenate([with_gripper(base, [-1.0, 1.0]) for base in bases]))
    commands["demo"].append(demo[:, -1] > 0)
    commands["actor"].append(actor[:, -1] > 0)
    for i, name in enumerate(arms):
      commands[f"critic at {name}"].append(q[:, 2 * i + 1] > q[:, 2 * i])
  return commands


def gripper_lead(commands, demo_commands, max_shift: int = 15) -> tuple[int, float, float]:
  """How far ahead of the demos a gripper command runs: the shift k in [-max_shift, max_shift]
  at which `commands` at step t agree best with the demo's at t + k (the mean over trajectories
  of the agreeing share of their overlapping steps); returns (k, agreement at k, agreement at 0).
  k > 0: the command switches k steps before the demo's."""
  agreement = {}
  for shift in range(-max_shift, max_shift + 1):
    shares = []
    for command, demo in zip(commands, demo_commands):
      lo, hi = max(0, -shift), min(len(demo), len(demo) - shift)
      if hi > lo:
        shares.append(np.mean(np.asarray(command)[lo:hi]
                              == np.asarray(demo)[lo + shift:hi + shift]))
    agreement[shift] = float(np.mean(shares))
  best = max(agreement, key=lambda k: (agreement[k], -abs(k)))
  return best, agreement[best], agreement[0]


def gripper_sweep(state, agent_config, trajectories, grid, *, base: str,
                  actors=None) -> np.ndarray:
  """(steps, len(grid)) min-ensemble Q on the approach steps of `trajectories`, the action's
  gripper set to each grid value; base "actor" (the deterministic action) or "demo"."""
  return _sweep(state, agent_config, trajectories,
                lambda actor, demo: with_gripper(actor if base == "actor" else demo, grid),
                approach=True, actors=actors)


def line_sweep(state, agent_config, trajectories, weights, *, approach: bool,
               demo_gripper: bool = False, actors=None) -> np.ndarray:
  """(steps, len(weights)) min-ensemble Q at (1 - l) a_actor + l a_demo for each l in `weights`,
  at every step of `trajectories` (approach: only the steps before each demo's first close);
  demo_gripper: the actor's action takes the demo's gripper command, so only the arm moves."""
  def path(actor, demo):
    if demo_gripper:
      actor = np.concatenate([actor[:, :-1], demo[:, -1:]], axis=1)
    return np.stack([(1.0 - w) * actor + w * demo for w in weights])

  return _sweep(state, agent_config, trajectories, path, approach=approach, actors=actors)


def line_summary(q: np.ndarray) -> dict:
  """From line_sweep's rows: the mean Q(l) - Q(0), the share of steps preferring the demo's
  action, and among those the share rising monotonically and the mean dip below Q(0)."""
  q = q - q[:, :1]
  prefers = q[:, -1] > 0
  rising = np.all(np.diff(q, axis=1) >= 0, axis=1)
  dip = q.min(axis=1)
  return {"mean": q.mean(axis=0), "prefers_demo": float(prefers.mean()),
          "rising_where_preferred": float(rising[prefers].mean()) if prefers.any() else np.nan,
          "dip_where_preferred": float(dip[prefers].mean()) if prefers.any() else np.nan}


DEMOS = {"heldout": None, "target": "target_path", "prior": "prior_path"}


def demos(metadata, which: str = "heldout") -> list:
  """The trajectories of `which` DEMOS a checkpoint's config names, one-hot in its vocabulary."""
  from ptr_jax import compatibility, selection
  from ptr_jax.data.vocab import TaskVocabulary

  config = compatibility.config_from_json(metadata["config"])
  if DEMOS[which]:
    with config.unlocked():
      config.data.heldout_path = config.data[DEMOS[which]]
  trajectories = selection.heldout_trajectories(config, TaskVocabulary.from_dict(metadata["vocab"]),
                                                allow_training_episodes=which != "heldout")
  return trajectories[::60][:20] if which == "prior" else trajectories


def main(phase_dirs, points: int = 9, which: str = "heldout", at_step: int | None = None):
  from ptr_jax import checkpoints, compatibility, evaluation

  grid, weights = np.linspace(-1.0, 1.0, points), np.linspace(0.0, 1.0, points)
  print("g:", " ".join(f"{g:+.2f}" for g in grid), "| l:", " ".join(f"{w:.3f}" for w in weights),
        f"| {which} demos")
  for phase_dir in phase_dirs:
    step = evaluation.selected_step(phase_dir)[0] if at_step is None else at_step
    state, metadata, _ = checkpoints.restore(phase_dir, step=step)
    trajectories = demos(metadata, which)
    agent_config = compatibility.stored_agent_config(metadata)
    actors = actor_actions(state, agent_config, trajectories)  # once, for every sweep below
    for base in ("actor", "demo"):
      q = gripper_sweep(state, agent_config, trajectories, grid, base=base, actors=actors)
      q = q - q[:, :1]
      rising = np.mean(np.all(np.diff(q, axis=1) >= 0, axis=1))
      print(f"{phase_dir} step {step}, {base}'s arm: Q(g) - Q(-1) "
            + " ".join(f"{v:+.2f}" for v in q.mean(axis=0)) + f"; rising at {rising:.0%}")
    for approach, demo_gripper in itertools.product((False, True), (False, True)):
      line = line_summary(line_sweep(state, agent_config, trajectories, weights,
                                     approach=approach, demo_gripper=demo_gripper,
                                     actors=actors))
      print(f"{phase_dir} step {step}, actor -> demo ({'approach' if approach else 'all steps'}"
            f"{', the demo gripper' if demo_gripper else ''}): "
            "Q(l) - Q(0) " + " ".join(f"{v:+.2f}" for v in line["mean"])
            + f"; prefers demo at {line['prefers_demo']:.0%}, of those rising at "
            f"{line['rising_where_preferred']:.0%}, dip {line['dip_where_preferred']:+.2f}")
    commands = gripper_commands(state, agent_config, trajectories, actors=actors)
    for name in [name for name in commands if name != "demo"]:
      shift, best, at_zero = gripper_lead(commands[name], commands["demo"])
      print(f"{phase_dir} step {step}, the gripper of the {name} leads the demo's by {shift:+d} "
            f"steps (agrees at {best:.0%}; at 0: {at_zero:.0%})")


if __name__ == "__main__":
  flags = dict(a[2:].split("=", 1) for a in sys.argv[1:] if a.startswith("--") and "=" in a)
  dirs = [a for a in sys.argv[1:] if not a.startswith("--")]
  if (not dirs or set(flags) - {"demos", "step"} or flags.get("demos", "heldout") not in DEMOS
      or not flags.get("step", "0").isdigit()):
    sys.exit(__doc__)
  main(dirs, which=flags.get("demos", "heldout"),
       at_step=int(flags["step"]) if "step" in flags else None)
