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
    selection_plots.plot_q_curves(scores, "q_curves.png", selected_step=best.step)
    selection_plots.plot_actions(best, [t.actions for t in trajectories], "actions.png")

The measures are `selection_measures`', the figures `selection_plots`'.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Sequence

import numpy as np
import tqdm

from ptr_jax import checkpoints, compatibility
from ptr_jax.data.vocab import TaskVocabulary
from ptr_jax.selection_measures import (CRITIC_SHARES, Q_MEASURES, CheckpointScore, Heldout,
                                        critic_shares, selection_score, squared_errors)
from ptr_jax.selection_plots import plot_action_mse, plot_actions, plot_q_curves
from ptr_jax.data.memory import InMemoryDataset
from ptr_jax.training_data import load_datasets, with_vocabulary
from ptr_jax.types import Batch
from ptr_jax.workdirs import last_phase_workdir

SELECTION_FILE = "selection.json"
PLOT_FILE = "q_curves.png"
MSE_PLOT_FILE = "action_mse.png"
ACTIONS_PLOT_FILE = "actions.png"
METRICS = {"cql": "mean Spearman rho(min_i Q_i(s_t, a_t), t) over held-out trajectories",
           "bc": "minus the mean squared error of the deterministic policy's normalised actions "
                 "on held-out trajectories"}
BC_METRICS = ("heldout_action_mse", "last")
# The selected checkpoint's held-out measures that selection.json records as selected_<name>.
SELECTED_MEASURES = ("action_mse", "action_mse_per_dim") + CRITIC_SHARES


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
  agent_config = compatibility.stored_agent_config(metadata)
  vocab_size = len(metadata["vocab"]["names"])
  if trajectories and trajectories[0].tasks.shape[-1] != vocab_size:
    raise ValueError(f"held-out trajectories have {trajectories[0].tasks.shape[-1]}-way one-hot "
                     f"tasks, the checkpoints a vocabulary of {vocab_size}")
  template = checkpoints.abstract_state(agent_config, vocab_size=vocab_size,
                                        image_size=int(metadata["image_size"]))
  heldout = Heldout.put(trajectories)
  measures = ("action",) + (Q_MEASURES if agent_config.kind == "cql" else ())
  scores = []
  for step in tqdm.tqdm(sorted(steps), desc="score checkpoints", disable=not progress,
                        dynamic_ncols=True):
    state, _, _ = checkpoints.restore(workdir, template, step=step)
    measured = heldout.measure(state, agent_config, measures)
    trajectory_dims = [squared_errors(predicted, trajectory).mean(axis=0)  # (A,) each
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


def episode_digests(dataset: InMemoryDataset) -> list[str]:
  """One sha256 per episode of its states and actions: what identifies a demonstration.

  Not its key (file_path#episode_id): the simulator names episodes by dataset and position, so
  the held-out demos that `launch.generate_data --seed=1` writes carry the very keys of the
  training demos (seed 0) while being other demonstrations.
  """
  starts = dataset.episode_starts
  return [hashlib.sha256(np.ascontiguousarray(dataset.states[start:end]).tobytes() +
                         np.ascontiguousarray(dataset.actions[start:end]).tobytes()).hexdigest()
          for start, end in zip(starts[:-1], starts[1:])]


def check_heldout_disjoint(heldout: InMemoryDataset, target: InMemoryDataset | None,
                           data_config) -> None:
  """Refuses held-out episodes that are also training target episodes (same states and
  actions), naming how many: scores on demos the checkpoints were trained on select for
  memorisation, not for the critic the paper looks for."""
  if target is None:
    return
  training = set(episode_digests(target))
  overlap = sum(digest in training for digest in episode_digests(heldout))
  if overlap:
    where = (f"config.data.heldout_path={data_config.get('heldout_path')!r}"
             if data_config.get("heldout_path") else "the held-out split")
    raise ValueError(
        f"{overlap} of the {heldout.num_episodes} held-out episodes ({where}) are also training "
        f"episodes of config.data.target_path={data_config.target_path!r} (the same states and "
        "actions): selection would score the checkpoints on data they were trained on. Hold out "
        "other demos (launch.generate_data --datasets=target with another --seed and "
        "--out_dir), or set config.data.heldout_path=None and "
        "config.data.heldout_fraction > 0 to split them off the target data")


def heldout_trajectories(config, vocab: TaskVocabulary, *,
                         allow_training_episodes: bool = False) -> list[Batch]:
  """The held-out target episodes that `config.data` names, each a Batch of its steps in time
  order with one-hot tasks of `vocab` (a checkpoint's vocabulary); ValueError if it names
  none, or names episodes that are also training target episodes (`check_heldout_disjoint`),
  unless allow_training_episodes (diagnostics that read the training demos on purpose)."""
  _, target, heldout = load_datasets(config.data, include_prior=False)
  if heldout is None:
    raise ValueError("checkpoint selection needs held-out target episodes: set "
                     "config.data.heldout_path or config.data.heldout_fraction > 0"
                     + ("" if config.agent.kind == "cql" else
                        " (or config.selection.bc_metric='last' for the last checkpoint)"))
  if not allow_training_episodes:
    check_heldout_disjoint(heldout, target, config.data)
  return with_vocabulary(heldout, vocab).trajectories()


def run(config, workdir: str, *, progress: bool = True) -> dict:
  """What `launch.select_checkpoint` calls: score every checkpoint of the experiment's last
  phase (<workdir>/finetune if it exists, else <workdir>/pretrain) on the held-out target
  episodes the config names, write selection.json and its plot beside the checkpoints and
  return the record. CQL checkpoints are scored by their Q curves, BC ones by their held-out
  action MSE; with config.selection.bc_metric "last" a BC run's last checkpoint is selected,
  unscored."""
  phase_dir = last_phase_workdir(workdir)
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
