"""Where a training phase starts: fresh parameters, its own latest checkpoint (resuming), or the
pre-training run that fine-tuning continues; and the metadata every checkpoint records.

A resumed run must be the run that wrote the checkpoint: the same seed, agent and phase entry,
except for the loop lengths and logging (`RESUMABLE_KEYS`), and the same data (by fingerprint).
Fine-tuning checks the agent config, vocabulary, action bounds and image size of the run it
continues and logs a warning when the prior data differ from pre-training's. Compatibility is
checked on the metadata first: a mismatched config would otherwise fail inside orbax with a
shape error instead of naming the field.

Faults. `preflight` refuses, before any data is read, step counts and sizes that cannot train
and a fine-tuning start from a pre-training run that did not finish (its latest checkpoint is
not the step its config ends at), unless `finetune.init_step` names the checkpoint to start
from. A resumed run whose latest checkpoint cannot be read moves it aside
(`checkpoints.move_aside`) and resumes from the newest intact one, saying so; a config mismatch
is refused as before. Seeds trained together whose checkpoints a kill left at different steps
resume from the newest step they all hold (`align_seed_runs`). Wherever a phase starts, the rows
of metrics.jsonl past its start step (written by a run that was cut before its next checkpoint)
are dropped, so that every step is logged once.
"""

from __future__ import annotations

import logging
import os

import jax
from jax.sharding import Mesh

from ptr_jax import checkpoints, compatibility, host_shares, metrics_writer, parallel
from ptr_jax.agents import configs as agent_configs
from ptr_jax.agents import get_agent
from ptr_jax.agents.common import AgentState
from ptr_jax.data.mixing import MixingSchedule
from ptr_jax.dispatch import SEED_BATCHINGS
from ptr_jax.training_data import TrainData

# A fresh phase's timing record (`initial_state`).
FRESH_TIMING = dict(train_seconds=0.0, seeds_trained_together=1)

# Phase-config keys a resumed run may change (they do not change what any step computes, but
# for float rounding in seed_batching's case).
RESUMABLE_KEYS = ("num_steps", "log_every", "checkpoint_every", "max_to_keep",
                  "updates_per_dispatch", "seed_batching")


def resume_ignore(config, phase: str) -> list[str]:
  """Experiment-config keys a resumed run may change: every top-level entry except seed and this
  phase, and this phase's loop lengths. (The agent is compared on its own, with the fields added
  since the checkpoint at their defaults: `compatibility.stored_agent_json`.)"""
  ignore = []
  for key in config.keys():
    if key not in ("seed", phase):
      ignore += [key, f"{key}."]
  return ignore + [f"{phase}.{key}" for key in RESUMABLE_KEYS]


def stored_metadata(workdir: str, step: int | None = None) -> dict:
  """Checkpoint `step`'s metadata (default: the latest), its agent config without the options the
  learner no longer has (`agents.configs.without_removed_options`), so older runs still resume."""
  metadata = checkpoints.restore_metadata(workdir, step)
  return {**metadata,
          "agent_config": agent_configs.without_removed_options(metadata["agent_config"])}


def checkpoint_metadata(config, phase: str, data: TrainData, init: dict | None) -> dict:
  """What every checkpoint of a phase records beside the state, so that it describes itself: the
  configs, the vocabulary, the action bounds and labelling the policy needs, the data's
  fingerprint and the run fine-tuning started from (`init`)."""
  transitions = data.transitions
  return {
      "agent_config": compatibility.config_to_json(config.agent),
      "config": compatibility.config_to_json(config),
      "phase": phase,
      "vocab": data.vocab.to_dict(),
      "action_bounds": compatibility.action_bounds_to_json(transitions.action_bounds),
      "image_size": transitions.image_size,
      "transitions": {"camera": transitions.camera, "reward_steps": transitions.reward_steps,
                      "reward_scale": transitions.reward_scale,
                      "reward_shift": transitions.reward_shift},
      "dataset_fingerprint": dict(data.fingerprint),
      "init": init,
  }


def check_phase_config(config, phase: str) -> None:
  """Refuses a phase config that cannot train: no steps, no rows, no logging or checkpoint
  interval, a tau outside [0, 1], a prior/target mix with no prior rows, a negative
  max_to_keep or finetune.init_step. Each message names the key, its value and what it needs."""
  phase_config = config[phase]

  def value(key: str):
    found = phase_config.get(key)
    if found is None:
      raise ValueError(f"config.{phase}.{key} is not set; set it with --config.{phase}.{key}=N")
    return found

  for key, minimum, why in (
      ("num_steps", 1, "a phase of no steps trains and saves nothing"),
      ("batch_size", 1, "each update needs at least one transition"),
      ("log_every", 1, "the interval between metric rows, in steps"),
      ("checkpoint_every", 1, "the interval between checkpoints, in steps")):
    if value(key) < minimum:
      raise ValueError(f"config.{phase}.{key} must be >= {minimum}, got {value(key)} ({why})")
  if (phase_config.get("max_to_keep") or 0) < 0:  # None and 0 keep every checkpoint
    raise ValueError(f"config.{phase}.max_to_keep must be >= 0 (0 keeps every checkpoint), got "
                     f"{phase_config.max_to_keep}")
  tau = value("tau")
  if not 0.0 <= tau <= 1.0:
    raise ValueError(f"config.{phase}.tau must be in [0, 1] (the prior fraction of each batch), "
                     f"got {tau}")
  batch_size = value("batch_size")
  if 0.0 < tau < 1.0 and MixingSchedule(tau=tau).prior_count(0, batch_size) == 0:
    raise ValueError(f"config.{phase}.batch_size={batch_size} with tau={tau} gives "
                     f"floor({batch_size} x {tau}) = 0 prior rows per batch, a target-only run; "
                     "use a larger batch_size, or tau=0 for a target-only run")
  per_dispatch = phase_config.get("updates_per_dispatch", 1)
  for key in ("log_every", "checkpoint_every"):
    if per_dispatch < 1 or phase_config[key] % per_dispatch:
      raise ValueError(f"config.{phase}.updates_per_dispatch={per_dispatch} must be >= 1 and "
                       f"divide config.{phase}.{key}={phase_config[key]} (log and checkpoint "
                       "steps end a dispatch)")
  seed_batching = phase_config.get("seed_batching", "vmap")
  if seed_batching not in SEED_BATCHINGS:
    raise ValueError(f"config.{phase}.seed_batching={seed_batching!r} is not one of "
                     f"{SEED_BATCHINGS}")
  init_step = phase_config.get("init_step")
  if phase == "finetune" and init_step is not None and init_step < 0:
    raise ValueError(f"config.finetune.init_step must be a checkpoint step (>= 0), got "
                     f"{init_step}")


def _phase_end(metadata: dict) -> int | None:
  """The step at which the run that wrote `metadata` ends: where it started (its init step,
  0 for pre-training) plus its config's num_steps; None for checkpoints that lack the config."""
  phase = metadata.get("phase")
  num_steps = (metadata.get("config") or {}).get(phase, {}).get("num_steps")
  if num_steps is None:
    return None
  return int((metadata.get("init") or {}).get("step", 0)) + int(num_steps)


_DAMAGED_INIT_HINT = ("Re-run that phase's launcher on its workdir (it moves the damaged "
                      "checkpoint aside and trains again from the newest intact one), or "
                      "fine-tune from an intact checkpoint with --config.finetune.init_step=N")


def finetune_start(config, init_workdir: str) -> int:
  """The checkpoint step of `init_workdir` that fine-tuning starts from: config.finetune.
  init_step when set (it must exist), else the latest checkpoint, which must end that run
  (a pre-training stopped at 40 of 48 steps is refused, naming both numbers)."""
  steps = checkpoints.all_steps(init_workdir)
  if not steps:
    raise FileNotFoundError(
        f"fine-tuning continues the run in {init_workdir}, which has no checkpoint: run "
        "launch.pretrain with the same --config and --workdir first, or point "
        "--config.finetune.init_workdir at a pre-training run's workdir")
  init_step = config.finetune.get("init_step")
  if init_step is not None:
    if init_step not in steps:
      raise ValueError(f"config.finetune.init_step={init_step}: {init_workdir} has no checkpoint "
                       f"at that step; its checkpoints: {steps}")
    return int(init_step)
  try:
    metadata = checkpoints.restore_metadata(init_workdir, steps[-1])
  except checkpoints.DamagedCheckpointError as error:
    raise checkpoints.DamagedCheckpointError(init_workdir, error.step, error.cause,
                                             _DAMAGED_INIT_HINT) from error
  end = _phase_end(metadata)
  if end is None:
    logging.warning("cannot tell whether the run in %s finished (its checkpoints record no "
                    "config); fine-tuning from its latest checkpoint, step %d", init_workdir,
                    steps[-1])
  elif steps[-1] != end:
    phase = metadata.get("phase")
    raise ValueError(
        f"fine-tuning needs a finished {phase} run, and the one in {init_workdir} is not: its "
        f"latest checkpoint is step {steps[-1]}, its config ends it at step {end} "
        f"(config.{phase}.num_steps={metadata['config'][phase]['num_steps']}). Finish it (re-run "
        f"launch.{phase} with the same --config and --workdir: it resumes from step {steps[-1]}), "
        f"or fine-tune from a checkpoint of your choice with --config.finetune.init_step=N "
        f"(its checkpoints: {steps})")
  return steps[-1]


def preflight(config, workdir: str, phase: str, init_workdir: str | None) -> None:
  """What `train_seeds` and `run_seeds` check before any data is read or anything compiled:
  the phase config (`check_phase_config`) and, for a fine-tuning run that is not resuming, the
  run it starts from (`finetune_start`)."""
  check_phase_config(config, phase)
  if phase == "finetune" and not checkpoints.all_steps(workdir):
    if init_workdir is None:
      raise ValueError("phase 'finetune' needs init_workdir: the pre-training run to continue")
    finetune_start(config, init_workdir)


def _restore_newest_intact(workdir: str, check, restore):
  """(state, metadata, data_state) of the newest checkpoint of `workdir` that can be read.

  check(metadata) refuses an incompatible run (ValueError, raised as it is: a mismatch is no
  damage). The damaged checkpoints newer than the intact one are moved aside, each with a
  warning. If none can be read, nothing is moved (a fault common to all of them is more likely
  a library change than damage) and the newest one's DamagedCheckpointError says what to do.
  """
  steps = checkpoints.all_steps(workdir)
  damaged = []
  for step in reversed(steps):
    try:
      metadata = stored_metadata(workdir, step)
      check(metadata)
      restored = restore(workdir, step)
    except checkpoints.DamagedCheckpointError as error:
      damaged.append(error)
      continue
    for error in damaged:
      moved = (checkpoints.move_aside(workdir, error.step) if jax.process_index() == 0
               else "damaged_<step> (by process 0)")
      logging.warning("%s; moved it to %s", error, moved)
    if damaged:
      logging.warning("resuming from step %d, the newest intact checkpoint in %s", step,
                      checkpoints.checkpoint_dir(workdir))
    return restored
  newest = damaged[0]
  raise checkpoints.DamagedCheckpointError(
      workdir, newest.step, newest.cause,
      f"No checkpoint of that run can be read (steps {steps}). If their files are damaged, move "
      f"them aside (mv {newest.path} {os.path.dirname(newest.path)}/"
      f"{checkpoints.DAMAGED_PREFIX}{newest.step}, and the others alike) and re-run to train "
      "again from the start; if they are intact, they need the ptr_jax version that wrote them")


def align_seed_runs(workdirs) -> None:
  """Seeds trained together write a checkpoint step one seed after another; a run killed between
  those writes leaves some seeds a step ahead. This deletes, with a warning, each workdir's
  checkpoints newer than the newest step that all of them hold (none in common: all of them), so
  that the seeds resume from one step; the resumed run writes the deleted steps again, with the
  same values, since resuming is exact."""
  held = [set(checkpoints.all_steps(workdir)) for workdir in workdirs]
  if len({max(steps, default=-1) for steps in held}) <= 1:
    return
  common = max(set.intersection(*held), default=None)
  for workdir, steps in zip(workdirs, held):
    ahead = sorted(step for step in steps if common is None or step > common)
    if ahead:
      logging.warning("%s: deleting checkpoints %s, which not every seed trained with it reached; "
                      "the seeds resume together from %s", workdir, ahead,
                      f"step {common}" if common is not None else "the start")
      checkpoints.delete_steps(workdir, ahead)


def initial_state(config, workdir: str, phase: str, data: TrainData, mixer_factory,
                  init_workdir: str | None, frozen_agent: AgentState | None,
                  mesh: Mesh | None):
  """(state, mixer, init, timing) for a fresh or resumed run; init = {"workdir", "step"} of the
  checkpoint fine-tuning started from (None when pre-training); timing = {"train_seconds",
  "seeds_trained_together"} as the resumed checkpoint records them for its phase (0 and 1 for a
  fresh one; `train.TrainResult` says what they mean). The state is on the first local
  device, or replicated over `mesh` when one is given. The rows of <workdir>/metrics.jsonl past
  the step the phase starts from are dropped (the resumed run logs them again)."""
  agent_config = config.agent
  metrics_path = os.path.join(workdir, metrics_writer.JSONL_FILE)

  def template():
    return checkpoints.abstract_state(agent_config, vocab_size=data.vocab.size,
                                      image_size=data.transitions.image_size)

  def restore(source_workdir: str, step: int):
    # Onto the mesh whatever device count wrote the checkpoint (orbax stores whole arrays).
    target = template()
    shardings = None if mesh is None else parallel.state_shardings(target, mesh)
    return checkpoints.restore(source_workdir, target, step=step, shardings=shardings)

  def check_resumable(metadata: dict) -> None:
    # Compatibility is checked on the metadata first: a mismatched config would otherwise fail
    # inside orbax with a shape error instead of naming the field.
    if metadata.get("phase") != phase:
      raise ValueError(f"{workdir} holds a {metadata.get('phase')!r} run; this is a {phase!r} run "
                       "(use a separate workdir per phase)")
    compatibility.check_compatible(
        metadata, agent_config, data.vocab, action_bounds=data.transitions.action_bounds,
        image_size=data.transitions.image_size, dataset_fingerprint=data.fingerprint,
        exact_vocab=True, experiment_config=config,
        experiment_ignore=resume_ignore(config, phase))

  if checkpoints.all_steps(workdir):
    state, metadata, data_state = _restore_newest_intact(workdir, check_resumable, restore)
    init = metadata["init"]
    mixer = mixer_factory(init["step"] if init else 0)
    host_state = host_shares.host_data_state(data_state)
    if host_state is None:  # written by another number of hosts: only the step carries over
      mixer.step = int(metadata["step"])
    else:
      mixer.set_state(host_state)
    logging.info("resuming %s from step %d in %s", phase, metadata["step"], workdir)
    metrics_writer.drop_rows_after(metrics_path, int(metadata["step"]))
    return state, mixer, init, dict(
        train_seconds=float(metadata.get("train_seconds", 0.0)),
        seeds_trained_together=int(metadata.get("seeds_trained_together", 1)))
  if phase == "finetune":
    if init_workdir is None:
      raise ValueError("phase 'finetune' needs init_workdir: the pre-training run to continue")
    init_step = finetune_start(config, init_workdir)
    try:
      metadata = stored_metadata(init_workdir, init_step)
      compatibility.check_compatible(metadata, agent_config, data.vocab,
                                   action_bounds=data.transitions.action_bounds,
                                   image_size=data.transitions.image_size)
      state, metadata, _ = restore(init_workdir, init_step)
    except checkpoints.DamagedCheckpointError as error:
      raise checkpoints.DamagedCheckpointError(init_workdir, error.step, error.cause,
                                               _DAMAGED_INIT_HINT) from error
    prior_fingerprint = (metadata.get("dataset_fingerprint") or {}).get("prior")
    if prior_fingerprint and prior_fingerprint != data.fingerprint.get("prior", prior_fingerprint):
      logging.warning("fine-tuning on prior data (%s) other than pre-training's (%s)",
                      data.fingerprint.get("prior"), prior_fingerprint)
    init = {"workdir": os.path.abspath(init_workdir), "step": int(metadata["step"])}
    mixer = mixer_factory(init["step"])
    mixer.step = init["step"]  # the schedule counts global steps: tau applies from here on
    logging.info("fine-tuning from step %d of %s", init["step"], init_workdir)
    metrics_writer.drop_rows_after(metrics_path, init["step"])
    return state, mixer, init, FRESH_TIMING
  metrics_writer.drop_rows_after(metrics_path, 0)
  agent = get_agent(agent_config.kind)
  batch = checkpoints.example_batch(agent_config, vocab_size=data.vocab.size,
                                    image_size=data.transitions.image_size)
  rng = jax.random.key(config.seed)
  extra = (frozen_agent,) if agent_config.kind == "bc" and agent_config.awbc.enabled else ()
  state = agent.create(agent_config, rng, batch, *extra)
  if mesh is not None:
    return parallel.put_state(state, mesh), mixer_factory(0), None, FRESH_TIMING
  # Committed to the device a restore places it on, so fresh and resumed runs share one
  # compiled update (jit keys its cache on whether arguments are committed).
  return jax.device_put(state, jax.local_devices()[0]), mixer_factory(0), None, FRESH_TIMING
