"""Simulated evaluation of a trained run: its selected checkpoint's policy on the suite's tasks.

    record = evaluation.run(config, workdir)   # after launch.select_checkpoint

The checkpoint is the one `selection.json` names (the last one when no selection was made);
each task of `config.eval.tasks` (default: the suite's target tasks) is rolled out on
`config.eval.num_episodes` fixed initial states with `envs.evaluate`, with the deterministic
policy (tanh(mean) for PTR), as the paper evaluates. Writes <phase dir>/eval.json and rollout
GIFs under <phase dir>/videos. `envs` (MuJoCo) is imported only here, when called.
config.eval.every_checkpoint also evaluates every scored checkpoint, to measure how well the
selection score predicts success.
"""

from __future__ import annotations

import json
import os
import time

from ptr_jax import checkpoints, selection, selection_measures, workdirs
from ptr_jax.policy import load_policy

EVAL_FILE = "eval.json"


def selected_step(phase_dir: str) -> tuple[int, float | None]:
  """(step, selection score) from <phase_dir>/selection.json, else (latest step, None)."""
  return _selected(phase_dir)[:2]


# eval.json's names for the selected checkpoint's held-out measures (selection.SELECTED_MEASURES).
_HELDOUT_MEASURES = {"heldout_action_mse": "action_mse",
                     "heldout_action_mse_per_dim": "action_mse_per_dim",
                     **{name: name for name in selection_measures.CRITIC_SHARES}}


def _selected(phase_dir: str) -> tuple[int, float | None, dict]:
  """`selected_step` plus the selected checkpoint's held-out measures: its action MSE, overall
  and per action dimension, and (CQL) the fractions of held-out steps where its critic prefers
  the demonstrated action to the actor's and to itself with the gripper flipped (on all steps
  and on the approach before the first close), and where its gradient pulls the actor toward
  it (None when unscored; `selection_measures.CheckpointScore`)."""
  record = _selection_record(phase_dir)
  if record is not None:
    return (int(record["selected_step"]), record["selected_score"],
            {name: record.get(f"selected_{key}") for name, key in _HELDOUT_MEASURES.items()})
  step = checkpoints.latest_step(phase_dir)
  if step is None:
    raise FileNotFoundError(f"no checkpoint in {checkpoints.checkpoint_dir(phase_dir)}")
  return step, None, dict.fromkeys(_HELDOUT_MEASURES)


def _selection_record(phase_dir: str) -> dict | None:
  path = os.path.join(phase_dir, selection.SELECTION_FILE)
  if not os.path.exists(path):
    return None
  with open(path, encoding="utf-8") as file:
    return json.load(file)


def evaluate_checkpoint(config, phase_dir: str, step: int, *, videos: bool,
                        progress: bool = True) -> dict:
  """{"tasks": [EvalResult.to_dict() per task], "success_rate": mean over tasks} of one
  checkpoint's deterministic policy."""
  import envs  # pylint: disable=import-outside-toplevel  (MuJoCo, only when evaluating)
  policy = load_policy(phase_dir, step=step)
  eval_config = config.eval
  suite = envs.suites.get_suite(config.suite)
  results = []
  for task in list(eval_config.tasks) or list(suite.target_tasks):
    result = envs.evaluate(
        lambda images, states, task=task: policy.normalized_actions(images, states, task),
        suite=suite, task=task, num_episodes=eval_config.num_episodes, seed=eval_config.seed,
        backend=eval_config.backend, image_size=policy.image_size,
        video_dir=os.path.join(phase_dir, "videos") if videos and eval_config.num_videos else None,
        num_videos=eval_config.num_videos, max_steps=eval_config.max_steps or None,
        batch_size=eval_config.get("batch_size") or None,
        action_bounds=policy.action_bounds, progress=progress)
    results.append(result.to_dict())
  return {"tasks": results,
          "success_rate": sum(result["success_rate"] for result in results) / len(results)}


def _selection_vs_success(config, phase_dir: str, selected: int, selected_rate: float,
                          progress: bool) -> dict:
  """Scores, success rates and Spearman's rho over every scored checkpoint of phase_dir; the
  selected checkpoint's success rate is given (already measured), the others are evaluated."""
  record = _selection_record(phase_dir)
  if record is None:
    raise FileNotFoundError(f"eval.every_checkpoint needs {phase_dir}/{selection.SELECTION_FILE}"
                            " (run launch.select_checkpoint first)")
  if record["metric"] is None:
    raise ValueError(f"eval.every_checkpoint measures the selection score against success, but "
                     f"{phase_dir} has no scores ({record['reason']}); score the checkpoints "
                     f"(config.selection.bc_metric='heldout_action_mse' for BC runs)")
  scored = {entry["step"]: entry["score"] for entry in record["checkpoints"]}
  if len(scored) < 2:
    raise ValueError(f"eval.every_checkpoint needs at least 2 scored checkpoints in "
                     f"{phase_dir}, found {len(scored)} (run launch.select_checkpoint first)")
  steps = sorted(scored)
  rates = [selected_rate if other == selected else
           evaluate_checkpoint(config, phase_dir, other, videos=False,
                               progress=progress)["success_rate"]
           for other in steps]
  scores = [scored[other] for other in steps]
  # Undefined (None) when every checkpoint has the same success rate, e.g. all fail.
  defined = len(set(rates)) > 1 and len(set(scores)) > 1
  return {"steps": steps, "scores": scores, "success_rates": rates,
          "spearman": selection_measures.spearman(scores, rates) if defined else None}


def _write(phase_dir: str, record: dict) -> None:
  with open(os.path.join(phase_dir, EVAL_FILE), "w", encoding="utf-8") as file:
    json.dump(record, file, indent=1)


def run(config, workdir: str, *, progress: bool = True,
        every_checkpoint: bool | None = None) -> dict:
  """Evaluates the experiment in `workdir` (its finetune phase if present, else pretrain) and
  returns the eval.json record: per task the success rate with its Wilson 95% interval.

  With config.eval.every_checkpoint, every scored checkpoint is evaluated too and the record's
  "selection_vs_success" holds their scores, success rates and Spearman's rho between the two:
  how well the selection metric predicts simulated success (None when either is the same at
  every checkpoint, e.g. when every checkpoint fails). every_checkpoint: overrides the config's
  (False: the selected checkpoint only; `add_selection_vs_success` adds the rest later).
  """
  phase_dir = workdirs.last_phase_workdir(workdir)
  step, score, heldout = _selected(phase_dir)
  start = time.perf_counter()
  record = {"method": config.get("method"), "suite": config.suite, "seed": config.seed,
            "step": step, "selection_score": score, **heldout,
            **evaluate_checkpoint(config, phase_dir, step, videos=True, progress=progress)}
  if config.eval.every_checkpoint if every_checkpoint is None else every_checkpoint:
    record["selection_vs_success"] = _selection_vs_success(config, phase_dir, step,
                                                           record["success_rate"], progress)
  record["eval_seconds"] = time.perf_counter() - start
  _write(phase_dir, record)
  return record


def add_selection_vs_success(config, workdir: str, *, progress: bool = True) -> dict:
  """For a run already evaluated (its eval.json exists) without every_checkpoint: evaluates its
  other scored checkpoints, adds "selection_vs_success" to eval.json and returns it (as `run`
  computes it; the selected checkpoint is not evaluated again)."""
  phase_dir = workdirs.last_phase_workdir(workdir)
  with open(os.path.join(phase_dir, EVAL_FILE), encoding="utf-8") as file:
    record = json.load(file)
  record["selection_vs_success"] = _selection_vs_success(config, phase_dir, record["step"],
                                                         record["success_rate"], progress)
  _write(phase_dir, record)
  return record["selection_vs_success"]
