r"""Does a policy command the demonstrator's motion, or a shrunken copy of it? And what would the
full-size command have scored?

For a phase workdir's checkpoint (the latest unless --step) and an npz dataset of the
simulator's demonstrations, on every frame of the first --episodes demos:
- the mean length of the policy's normalised delta xyz against the demos' (`ratio`: 1 is the
  demonstrator's size), and per action dimension the least-squares slope of the policy's action
  on the demo's (label noise pulls a slope below 1 a little; a regressor that shrinks its output
  pulls it far below);
- with --scales, the success rate when the policy's delta xyz is multiplied by each factor before
  the environment gets it (clipped to the bounds), on the suite's evaluation initial states: what
  a full-size command would have scored with everything else the policy learned unchanged.

  python -m experiments.probes.action_scale runs/pp/bc_target_only/seed_0/pretrain \
      --data=runs/sim_data/heldout/ptr_sim_v4_pick_place_target.npz [--scales=1,1.45] \
      [--suite=pick_place] [--max_steps=40]
"""

from __future__ import annotations

import numpy as np
from absl import app, flags

FLAGS = flags.FLAGS


def _define_flags():
  """Defined when run as a program only: tests import this module beside the other probes,
  whose --episodes and --seed would otherwise clash with these."""
  flags.DEFINE_string("data", None, "An npz dataset of demonstrations (envs.load_episodes).")
  flags.DEFINE_integer("episodes", 30, "Demonstrations to compare on.")
  flags.DEFINE_integer("step", None, "The checkpoint (default: the latest).")
  flags.DEFINE_list("scales", [], "Factors on the policy's delta xyz to evaluate with.")
  flags.DEFINE_string("suite", "pick_place", "The suite whose evaluation initial states to use.")
  flags.DEFINE_string("task", None, "The task (default: the suite's first target task).")
  flags.DEFINE_integer("num_episodes", 50, "Evaluation episodes per scale.")
  flags.DEFINE_integer("max_steps", 0, "Evaluation step limit (0: the suite's for the task).")
  flags.DEFINE_integer("seed", 0, "Evaluation seed (the table's is 0).")


def scale_stats(predicted: np.ndarray, labels: np.ndarray) -> dict:
  """(N, A) predicted and demo actions, normalised -> the xyz length ratio and per-dimension
  slopes of predicted on labels."""
  if predicted.shape != labels.shape or predicted.ndim != 2 or predicted.shape[1] < 3:
    raise ValueError(f"scale_stats: expected two (N, A >= 3) arrays of one shape, got "
                     f"{predicted.shape} and {labels.shape}")
  lengths = np.linalg.norm(predicted[:, :3], axis=1), np.linalg.norm(labels[:, :3], axis=1)
  centred = labels - labels.mean(0)
  variance = (centred ** 2).sum(0)
  slopes = np.where(variance > 0, (centred * (predicted - predicted.mean(0))).sum(0)
                    / np.maximum(variance, 1e-12), np.nan)
  return dict(policy_xyz_length=float(lengths[0].mean()),
              demo_xyz_length=float(lengths[1].mean()),
              ratio=float(lengths[0].mean() / lengths[1].mean()),
              slopes=[round(float(s), 3) for s in slopes])


def scaled(actions: np.ndarray, factor: float) -> np.ndarray:
  """Normalised actions with delta xyz multiplied by `factor`, clipped to [-1, 1]."""
  out = np.array(actions, np.float32, copy=True)
  out[:, :3] *= factor
  return np.clip(out, -1.0, 1.0)


def main(argv):
  if len(argv) != 2 or not FLAGS.data:
    raise app.UsageError("usage: python -m experiments.probes.action_scale PHASE_DIR --data=NPZ")
  import envs
  from envs.generation import load_episodes
  from ptr_jax.policy import load_policy

  policy = load_policy(argv[1], step=FLAGS.step)
  episodes = load_episodes(FLAGS.data)[:FLAGS.episodes]
  predicted = np.concatenate([policy.normalized_actions(e.images["image_0"], e.states,
                                                        e.language_instruction)
                              for e in episodes])
  labels = np.concatenate([policy.action_bounds.normalize(e.actions) for e in episodes])
  print({"workdir": argv[1], "step": policy.step, "frames": len(labels),
         **scale_stats(predicted, labels)})
  suite = envs.suites.get_suite(FLAGS.suite)
  task = FLAGS.task or suite.target_tasks[0]
  for factor in map(float, FLAGS.scales):
    result = envs.evaluate(
        lambda images, states: scaled(policy.normalized_actions(images, states, task), factor),
        suite=suite, task=task, num_episodes=FLAGS.num_episodes, seed=FLAGS.seed,
        max_steps=FLAGS.max_steps or None, image_size=policy.image_size, progress=False,
        action_bounds=policy.action_bounds)
    low, high = result.interval
    print({"scale": factor, "success_rate": result.success_rate,
           "wilson_95": [round(low, 3), round(high, 3)], "lift_rate": result.lift_rate})


if __name__ == "__main__":
  _define_flags()
  app.run(main)
