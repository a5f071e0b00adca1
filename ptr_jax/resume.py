"""Where a training phase starts: fresh parameters, its own latest checkpoint (resuming), or the
pre-training run that fine-tuning continues; and the metadata every checkpoint records.

A resumed run must be the run that wrote the checkpoint: the same seed, agent and phase entry,
except for the loop lengths and logging (`RESUMABLE_KEYS`), and the same data (by fingerprint).
Fine-tuning checks the agent config, vocabulary, action bounds and image size of the run it
continues and logs a warning when the prior data differ from pre-training's. Compatibility is
checked on the metadata first: a mismatched config would otherwise fail inside orbax with a
shape error instead of naming the field.
"""

from __future__ import annotations

import logging
import os

import jax
from jax.sharding import Mesh

from ptr_jax import checkpoints, host_shares, parallel
from ptr_jax.agents import configs as agent_configs
from ptr_jax.agents import get_agent
from ptr_jax.agents.common import AgentState
from ptr_jax.training_data import TrainData

# Phase-config keys a resumed run may change (they do not change what any step computes).
RESUMABLE_KEYS = ("num_steps", "log_every", "checkpoint_every", "max_to_keep",
                  "updates_per_dispatch")


def resume_ignore(config, phase: str) -> list[str]:
  """Experiment-config keys a resumed run may change: every top-level entry except seed and this
  phase, and this phase's loop lengths. (The agent is compared on its own, with the fields added
  since the checkpoint at their defaults: `checkpoints.stored_agent_json`.)"""
  ignore = []
  for key in config.keys():
    if key not in ("seed", phase):
      ignore += [key, f"{key}."]
  return ignore + [f"{phase}.{key}" for key in RESUMABLE_KEYS]


def stored_metadata(workdir: str) -> dict:
  """The latest checkpoint's metadata in `workdir`, its agent config without the options the
  learner no longer has (`agents.configs.without_removed_options`)."""
  metadata = checkpoints.restore_metadata(workdir)
  return {**metadata,
          "agent_config": agent_configs.without_removed_options(metadata["agent_config"])}


def checkpoint_metadata(config, phase: str, data: TrainData, init: dict | None) -> dict:
  """What every checkpoint of a phase records beside the state, so that it describes itself: the
  configs, the vocabulary, the action bounds and labelling the policy needs, the data's
  fingerprint and the run fine-tuning started from (`init`)."""
  transitions = data.transitions
  return {
      "agent_config": checkpoints.config_to_json(config.agent),
      "config": checkpoints.config_to_json(config),
      "phase": phase,
      "vocab": data.vocab.to_dict(),
      "action_bounds": checkpoints.action_bounds_to_json(transitions.action_bounds),
      "image_size": transitions.image_size,
      "transitions": {"camera": transitions.camera, "reward_steps": transitions.reward_steps,
                      "reward_scale": transitions.reward_scale,
                      "reward_shift": transitions.reward_shift},
      "dataset_fingerprint": dict(data.fingerprint),
      "init": init,
  }


def initial_state(config, workdir: str, phase: str, data: TrainData, mixer_factory,
                  init_workdir: str | None, frozen_agent: AgentState | None,
                  mesh: Mesh | None):
  """(state, mixer, init, seconds) for a fresh or resumed run; init = {"workdir", "step"} of the
  checkpoint fine-tuning started from (None when pre-training); seconds = the wall time that the
  resumed checkpoint records for its phase (0 for a fresh one). The state is on the first local
  device, or replicated over `mesh` when one is given."""
  agent_config = config.agent

  def template():
    return checkpoints.abstract_state(agent_config, vocab_size=data.vocab.size,
                                      image_size=data.transitions.image_size)

  def restore(source_workdir: str, step: int):
    # Onto the mesh whatever device count wrote the checkpoint (orbax stores whole arrays).
    target = template()
    shardings = None if mesh is None else parallel.state_shardings(target, mesh)
    return checkpoints.restore(source_workdir, target, step=step, shardings=shardings)

  # Compatibility is checked on the metadata first: a mismatched config would otherwise fail
  # inside orbax with a shape error instead of naming the field.
  if checkpoints.latest_step(workdir) is not None:
    metadata = stored_metadata(workdir)
    if metadata.get("phase") != phase:
      raise ValueError(f"{workdir} holds a {metadata.get('phase')!r} run; this is a {phase!r} run "
                       "(use a separate workdir per phase)")
    checkpoints.check_compatible(
        metadata, agent_config, data.vocab, action_bounds=data.transitions.action_bounds,
        image_size=data.transitions.image_size, dataset_fingerprint=data.fingerprint,
        exact_vocab=True, experiment_config=config,
        experiment_ignore=resume_ignore(config, phase))
    state, metadata, data_state = restore(workdir, metadata["step"])
    init = metadata["init"]
    mixer = mixer_factory(init["step"] if init else 0)
    host_state = host_shares.host_data_state(data_state)
    if host_state is None:  # written by another number of hosts: only the step carries over
      mixer.step = int(metadata["step"])
    else:
      mixer.set_state(host_state)
    logging.info("resuming %s from step %d in %s", phase, metadata["step"], workdir)
    return state, mixer, init, float(metadata.get("train_seconds", 0.0))
  if phase == "finetune":
    if init_workdir is None:
      raise ValueError("phase 'finetune' needs init_workdir: the pre-training run to continue")
    metadata = stored_metadata(init_workdir)
    checkpoints.check_compatible(metadata, agent_config, data.vocab,
                                 action_bounds=data.transitions.action_bounds,
                                 image_size=data.transitions.image_size)
    state, metadata, _ = restore(init_workdir, metadata["step"])
    prior_fingerprint = (metadata.get("dataset_fingerprint") or {}).get("prior")
    if prior_fingerprint and prior_fingerprint != data.fingerprint.get("prior", prior_fingerprint):
      logging.warning("fine-tuning on prior data (%s) other than pre-training's (%s)",
                      data.fingerprint.get("prior"), prior_fingerprint)
    init = {"workdir": os.path.abspath(init_workdir), "step": int(metadata["step"])}
    mixer = mixer_factory(init["step"])
    mixer.step = init["step"]  # the schedule counts global steps: tau applies from here on
    logging.info("fine-tuning from step %d of %s", init["step"], init_workdir)
    return state, mixer, init, 0.0
  agent = get_agent(agent_config.kind)
  batch = checkpoints.example_batch(agent_config, vocab_size=data.vocab.size,
                                    image_size=data.transitions.image_size)
  rng = jax.random.key(config.seed)
  extra = (frozen_agent,) if agent_config.kind == "bc" and agent_config.awbc.enabled else ()
  state = agent.create(agent_config, rng, batch, *extra)
  if mesh is not None:
    return parallel.put_state(state, mesh), mixer_factory(0), None, 0.0
  # Committed to the device a restore places it on, so fresh and resumed runs share one
  # compiled update (jit keys its cache on whether arguments are committed).
  return jax.device_put(state, jax.local_devices()[0]), mixer_factory(0), None, 0.0
