r"""Q along the gripper command on the held-out demos' approach: is there a valley between
"closed" and "open" that the actor's gradient ascent cannot cross?

For each run's selected checkpoint (selection.json, else the latest) and each step of the
held-out demos' approach (before their first close, `selection.approach_steps`), the critic's
ensemble minimum Q(s, a) with a's gripper command (the last, normalised dimension) set to each
of 9 evenly spaced values from -1 (closed) to +1 (open), a being the actor's deterministic
action or the demo's; prints the mean over those steps of Q(g) - Q(-1), and the share of steps
at which Q rises monotonically from -1 to +1.

  python -m benchmarks.gripper_q runs/table/ptr/seed_0/finetune [more phase dirs]
"""

from __future__ import annotations

import sys

import numpy as np


def gripper_sweep(state, agent_config, trajectories, grid, *, base: str) -> np.ndarray:
  """(steps, len(grid)) min-ensemble Q on the approach steps of `trajectories`, the action's
  gripper set to each grid value; base "actor" (the deterministic action) or "demo"."""
  from ptr_jax import selection
  from ptr_jax.agents import cql

  rows = []
  for trajectory, mask in zip(trajectories,
                              selection.approach_steps([t.actions for t in trajectories])):
    index = np.nonzero(mask)[0]
    if not len(index):
      continue
    images, states, tasks = (trajectory.images[index], trajectory.states[index],
                             trajectory.tasks[index])
    actions = (np.asarray(cql.sample_actions(state, images, states, tasks, config=agent_config))
               if base == "actor" else np.asarray(trajectory.actions[index]))
    q = cql.q_values(state, images, states, tasks, cql.with_gripper(actions, grid),
                     config=agent_config)  # one encoding of the images for the whole grid
    rows.append(np.asarray(q).min(axis=0).T)
  return np.concatenate(rows)


def main(phase_dirs, points: int = 9):
  from ptr_jax import checkpoints, evaluation, selection
  from ptr_jax.data.vocab import TaskVocabulary

  grid = np.linspace(-1.0, 1.0, points)
  print("g:", " ".join(f"{g:+.2f}" for g in grid))
  for phase_dir in phase_dirs:
    step, _ = evaluation.selected_step(phase_dir)
    state, metadata, _ = checkpoints.restore(phase_dir, step=step)
    trajectories = selection.heldout_trajectories(
        checkpoints.config_from_json(metadata["config"]),
        TaskVocabulary.from_dict(metadata["vocab"]))
    agent_config = checkpoints.stored_agent_config(metadata)
    for base in ("actor", "demo"):
      q = gripper_sweep(state, agent_config, trajectories, grid, base=base)
      q = q - q[:, :1]
      rising = np.mean(np.all(np.diff(q, axis=1) >= 0, axis=1))
      print(f"{phase_dir} step {step}, {base}'s arm: Q(g) - Q(-1) "
            + " ".join(f"{v:+.2f}" for v in q.mean(axis=0)) + f"; rising at {rising:.0%}")


if __name__ == "__main__":
  if len(sys.argv) < 2:
    sys.exit(__doc__)
  main(sys.argv[1:])
