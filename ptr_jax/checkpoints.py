"""Orbax checkpoints of the full `AgentState`, self-describing and exactly resumable.

A checkpoint directory (`<workdir>/checkpoints/<step>/`) holds three orbax items:
  state       the whole AgentState (params, batch statistics, targets, optimiser states, frozen
              variables, rng, step), written by `StandardSave`;
  metadata    JSON: what the state means and what it was trained on (see `REQUIRED_METADATA`);
  data_state  JSON: the data sampler state (`BatchMixer.get_state()`), so a resumed run draws the
              very batches the interrupted run would have drawn.

Orbax writes every step to a temporary directory and renames it only once all items are on disk,
so a run killed mid-save leaves the previous checkpoint as the latest one; older checkpoints are
deleted (`prune`) only after a newer save succeeded. An interim checkpoint (`save(interim=True)`:
a run stopped off its cadence, by SIGTERM) is listed in checkpoints/interim_steps.json and
pruned once a regular checkpoint after it exists.

Faults. `save` refuses to start a checkpoint that the filesystem has no room for, and a disk that
fills during a save ends in one `CheckpointSpaceError` naming the path and the space needed, its
partial files removed. A checkpoint whose files cannot be read raises `DamagedCheckpointError`
(`resume` moves it aside and resumes from the newest intact one); a state that does not fit the
template still raises ValueError naming the leaves, since that is a config or code mismatch.

    checkpoints.save(workdir, state, step=100, metadata=meta, data_state=mixer.get_state())
    state, meta, data_state = checkpoints.restore(workdir)   # latest step, template from meta

Whether a run fits a checkpoint's metadata: `compatibility`; the policy a notebook restores:
`policy.load_policy`; orbax's errors read for what they mean: `orbax_errors`.
"""

from __future__ import annotations

import errno
import glob
import json
import os
import shutil
from typing import Any, Mapping

import jax
import numpy as np
import orbax.checkpoint as ocp

from ptr_jax import compatibility, orbax_errors
from ptr_jax.agents import get_agent
from ptr_jax.agents.common import AgentState
from ptr_jax.types import Batch

FORMAT_VERSION = 1
CHECKPOINT_SUBDIR = "checkpoints"
# metadata keys every checkpoint must carry (`restore` rebuilds the state template from them):
#   agent_config:  the agent's ml_collections config as JSON
#   vocab:         TaskVocabulary.to_dict()
#   action_bounds: {"low": [...], "high": [...]}, raw robot units
#   image_size:    side of the square frames the networks saw
REQUIRED_METADATA = ("agent_config", "vocab", "action_bounds", "image_size")
DAMAGED_PREFIX = "damaged_"  # checkpoints/damaged_<step>: a damaged checkpoint moved aside
INTERIM_FILE = "interim_steps.json"  # checkpoints/interim_steps.json: the interim steps


class DamagedCheckpointError(Exception):
  """A checkpoint whose files cannot be read (truncated, deleted or corrupted); `workdir`,
  `step` and `path` name it."""

  def __init__(self, workdir: str, step: int, cause: BaseException, hint: str = ""):
    self.workdir, self.step, self.cause = workdir, int(step), cause
    self.path = os.path.join(checkpoint_dir(workdir), str(int(step)))
    super().__init__(f"checkpoint {step} in {checkpoint_dir(workdir)} is damaged: its files "
                     f"cannot be read ({orbax_errors.summary(cause)})"
                     + (f". {hint}" if hint else ""))


class CheckpointSpaceError(OSError):
  """The filesystem of a checkpoint directory has no room for the next checkpoint."""

  def __init__(self, message: str):
    super().__init__(errno.ENOSPC, message)
    self.message = message

  def __str__(self) -> str:
    return self.message


def checkpoint_dir(workdir: str) -> str:
  """Where the orbax steps of `workdir` live."""
  return os.path.join(os.path.abspath(workdir), CHECKPOINT_SUBDIR)


def _manager(workdir: str, *, for_reading: bool = False) -> ocp.CheckpointManager:
  # Synchronous saves: the caller donates the state to the next update right after `save`.
  # (orbax's read_only option only logs warnings here; readers simply never save.)
  options = ocp.CheckpointManagerOptions(create=not for_reading,
                                         enable_async_checkpointing=False)
  return ocp.CheckpointManager(checkpoint_dir(workdir), options=options)


def latest_step(workdir: str) -> int | None:
  """The newest complete checkpoint step in `workdir`, or None when there is none."""
  if not os.path.isdir(checkpoint_dir(workdir)):
    return None
  with _manager(workdir, for_reading=True) as manager:
    return manager.latest_step()


def all_steps(workdir: str) -> list[int]:
  """Every complete checkpoint step in `workdir`, ascending."""
  if not os.path.isdir(checkpoint_dir(workdir)):
    return []
  with _manager(workdir, for_reading=True) as manager:
    return sorted(manager.all_steps())


def save(workdir: str, state: AgentState, *, step: int, metadata: Mapping[str, Any],
         data_state: Mapping[str, Any] | None, interim: bool = False) -> str:
  """Writes checkpoint `step` atomically and returns its directory; older ones stay (`prune`).

  metadata: JSON-ready dict with at least `REQUIRED_METADATA`; the step and the format version
    are added. data_state: JSON-ready sampler state (None when there is none).
  interim: a checkpoint off the run's cadence (a run stopped by SIGTERM), which `prune` deletes
    once a regular checkpoint after it exists.
  Raises CheckpointSpaceError, before writing anything, when the filesystem has less room than
  the checkpoint needs, and when it fills during the save (the partial files removed).
  """
  missing = [key for key in REQUIRED_METADATA if key not in metadata]
  if missing:
    raise ValueError(f"checkpoints.save: metadata lacks {missing}; required: "
                     f"{list(REQUIRED_METADATA)}")
  metadata = {**metadata, "step": int(step), "format_version": FORMAT_VERSION}
  steps = _finished_step_dirs(workdir)
  if step in steps:
    raise ValueError(f"checkpoints.save: step {step} already exists in {checkpoint_dir(workdir)}")
  needed = _bytes_needed(workdir, state, steps)
  if _free_bytes(checkpoint_dir(workdir)) < needed:
    raise _space_error(workdir, step, needed)
  try:
    with (_manager(workdir) as manager,
          orbax_errors.operation(orbax_errors.out_of_space)):
      saved = manager.save(int(step), args=ocp.args.Composite(
          state=ocp.args.StandardSave(state),
          metadata=ocp.args.JsonSave(metadata),
          data_state=ocp.args.JsonSave({"data_state": data_state})))
      manager.wait_until_finished()
  except Exception as error:  # pylint: disable=broad-except
    if not orbax_errors.out_of_space(error):
      raise
    for partial in glob.glob(os.path.join(checkpoint_dir(workdir), f"{int(step)}.orbax-*")):
      shutil.rmtree(partial, ignore_errors=True)  # the space it took is free again
    raise _space_error(workdir, step, needed) from error
  if not saved:
    raise RuntimeError(f"checkpoints.save: orbax declined to save step {step} in "
                       f"{checkpoint_dir(workdir)}")
  if interim:
    _write_interim_steps(workdir, interim_steps(workdir) + [int(step)])
  return os.path.join(checkpoint_dir(workdir), str(int(step)))


def interim_steps(workdir: str) -> list[int]:
  """The steps of `workdir` written as interim checkpoints (`save(interim=True)`) and not yet
  pruned, ascending."""
  path = os.path.join(checkpoint_dir(workdir), INTERIM_FILE)
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return sorted(int(step) for step in json.load(f))


def _write_interim_steps(workdir: str, steps: list[int]) -> None:
  if jax.process_index() != 0:
    return
  path = os.path.join(checkpoint_dir(workdir), INTERIM_FILE)
  if not steps:
    if os.path.exists(path):
      os.remove(path)
    return
  with open(path + ".tmp", "w") as f:
    json.dump(sorted(set(steps)), f)
  os.replace(path + ".tmp", path)


def prune(workdir: str, max_to_keep: int | None) -> None:
  """Deletes the interim checkpoints of `workdir` older than its newest regular one, then all but
  the newest `max_to_keep` checkpoints (None or 0 keeps all). The training loop calls it once a
  step's save succeeded, for seeds trained together once every seed's save did, so that a run
  killed mid-way leaves all of them a step in common."""
  steps = _finished_step_dirs(workdir)
  interim = [step for step in interim_steps(workdir) if step in steps]
  regular = [step for step in steps if step not in interim]
  superseded = [step for step in interim if regular and step < regular[-1]]
  delete_steps(workdir, superseded)
  steps = [step for step in steps if step not in superseded]
  if max_to_keep:
    delete_steps(workdir, steps[:-max_to_keep])
    steps = steps[-max_to_keep:]
  _write_interim_steps(workdir, [step for step in interim if step in steps])


def delete_steps(workdir: str, steps) -> None:
  """Deletes the checkpoints `steps` of `workdir`."""
  if steps:
    with _manager(workdir) as manager:
      for step in steps:
        manager.delete(int(step))


def _finished_step_dirs(workdir: str) -> list[int]:
  """The steps whose checkpoint directories orbax has finalised (renamed to the bare step),
  ascending, read from the filesystem alone. `save` uses this instead of `all_steps`: a reading
  CheckpointManager joins orbax's numbered barriers on several hosts, and whether the directory
  exists yet when a host looks depends on the other hosts' timing, which would shift the
  barrier names between hosts."""
  directory = checkpoint_dir(workdir)
  if not os.path.isdir(directory):
    return []
  return sorted(int(name) for name in os.listdir(directory) if name.isdigit())


def _bytes_needed(workdir: str, state: AgentState, steps: list[int]) -> int:
  """What the next checkpoint takes on disk: the latest one's size (the same state structure),
  else the state's bytes (orbax compresses, so that is an upper bound), plus 1 MiB of JSON."""
  if steps:
    directory = os.path.join(checkpoint_dir(workdir), str(steps[-1]))
    return 2**20 + sum(os.path.getsize(os.path.join(root, name))
                       for root, _, names in os.walk(directory) for name in names)
  return 2**20 + sum(int(np.prod(leaf.shape)) * (8 if jax.dtypes.issubdtype(
      leaf.dtype, jax.dtypes.prng_key) else leaf.dtype.itemsize) for leaf in jax.tree.leaves(state))


def _free_bytes(path: str) -> int:
  while not os.path.exists(path):  # before the first save: the workdir's filesystem
    path = os.path.dirname(path)
  return shutil.disk_usage(path).free


def _format_bytes(count: float) -> str:
  if count < 1024:
    return f"{int(count)} bytes"
  for unit in ("KiB", "MiB", "GiB", "TiB"):
    count /= 1024
    if count < 1024 or unit == "TiB":
      return f"{count:.1f} {unit}"
  raise AssertionError("unreachable")


def _space_error(workdir: str, step: int, needed: int) -> CheckpointSpaceError:
  latest = latest_step(workdir)
  resumes = (f"it resumes from checkpoint {latest}, the newest complete one" if latest is not None
             else "it starts again from step 0 (no checkpoint was saved)")
  return CheckpointSpaceError(
      f"out of disk space: checkpoint {step} needs about {_format_bytes(needed)} in "
      f"{checkpoint_dir(workdir)}, where {_format_bytes(_free_bytes(checkpoint_dir(workdir)))} "
      f"are free. Free space there (or move the workdir elsewhere) and re-run the same command: "
      f"{resumes}")


def _resolve_step(workdir: str, step: int | None) -> int:
  steps = all_steps(workdir)
  if not steps:
    raise FileNotFoundError(f"no checkpoint in {checkpoint_dir(workdir)}")
  if step is None:
    return steps[-1]
  if step not in steps:
    raise FileNotFoundError(f"no checkpoint at step {step} in {checkpoint_dir(workdir)}; "
                            f"steps: {steps}")
  return step


# What reading a damaged checkpoint raises: tensorstore's DATA_LOSS, OUT_OF_RANGE or NOT_FOUND
# (ValueError), truncated JSON (json.JSONDecodeError, a ValueError), a missing item (KeyError) or
# file (OSError).
_READ_ERRORS = (ValueError, KeyError, OSError)


def restore_metadata(workdir: str, step: int | None = None) -> dict:
  """Only the metadata of checkpoint `step` (default: the latest); cheap, no arrays are read.
  Raises DamagedCheckpointError when it cannot be read."""
  step = _resolve_step(workdir, step)
  with _manager(workdir, for_reading=True) as manager:
    try:
      restored = manager.restore(step, args=ocp.args.Composite(metadata=ocp.args.JsonRestore()))
      return dict(restored.metadata)
    except _READ_ERRORS as error:
      raise DamagedCheckpointError(workdir, step, error) from error


def move_aside(workdir: str, step: int) -> str:
  """Renames the damaged checkpoint `step` to checkpoints/damaged_<step> (damaged_<step>_<n> if
  that exists), out of the steps orbax lists but kept for inspection; returns the new path."""
  directory = checkpoint_dir(workdir)
  target = os.path.join(directory, f"{DAMAGED_PREFIX}{step}")
  suffix = 1
  while os.path.exists(target):
    target = os.path.join(directory, f"{DAMAGED_PREFIX}{step}_{suffix}")
    suffix += 1
  os.rename(os.path.join(directory, str(int(step))), target)
  return target


def example_batch(agent_config, *, vocab_size: int, image_size: int, batch_size: int = 2) -> Batch:
  """An all-zero Batch with the shapes a checkpoint's networks were built for."""
  action_dim = agent_config.action_dim
  images = np.zeros((batch_size, image_size, image_size, 3), np.uint8)
  vector = np.zeros((batch_size,), np.float32)
  return Batch(images=images, states=np.zeros((batch_size, 7), np.float32),
               actions=np.zeros((batch_size, action_dim), np.float32), rewards=vector,
               masks=vector, next_images=images, next_states=np.zeros((batch_size, 7), np.float32),
               tasks=np.eye(vocab_size, dtype=np.float32)[np.zeros(batch_size, np.int64)])


def abstract_state(agent_config, *, vocab_size: int, image_size: int):
  """The AgentState structure as jax.ShapeDtypeStructs (nothing is computed or allocated)."""
  agent = get_agent(agent_config.kind)
  batch = example_batch(agent_config, vocab_size=vocab_size, image_size=image_size)
  if agent_config.kind == "bc" and agent_config.awbc.enabled:
    frozen_config = agent_config.awbc.agent

    def create(rng):
      frozen_agent = get_agent(frozen_config.kind).create(frozen_config, rng, batch)
      return agent.create(agent_config, rng, batch, frozen_agent)
  else:
    def create(rng):
      return agent.create(agent_config, rng, batch)
  return jax.eval_shape(create, jax.random.key(0))


def _restore_target(template, shardings):
  """ShapeDtypeStructs with a sharding on every leaf: `shardings` when given, else the
  template's own (concrete arrays), else the first local device."""
  if shardings is not None:
    return jax.tree.map(lambda leaf, sharding: jax.ShapeDtypeStruct(
        leaf.shape, leaf.dtype, sharding=sharding), template, shardings)
  default = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

  def leaf_target(leaf):
    sharding = getattr(leaf, "sharding", None)
    return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding or default)
  return jax.tree.map(leaf_target, template)


def restore(workdir: str, state_template=None, *, step: int | None = None,
            shardings=None) -> tuple[AgentState, dict, dict | None]:
  """Restores checkpoint `step` (default: the latest) of `workdir`.

  state_template: an AgentState (arrays or ShapeDtypeStructs) giving structure, dtypes and, for
    arrays, placement; None rebuilds it from the checkpoint's metadata (agent config, vocabulary
    size, image size), which is what a notebook wants.
  shardings: optional pytree of jax.sharding.Sharding with the state's structure, to restore
    straight onto a device mesh.
  Returns (state, metadata, data_state); data_state is None when the run saved none.
  Raises FileNotFoundError when there is no such checkpoint, ValueError when its state does not
  match the template (the message names the differing arrays), DamagedCheckpointError when its
  files cannot be read.
  """
  step = _resolve_step(workdir, step)
  metadata = restore_metadata(workdir, step)
  if state_template is None:
    state_template = abstract_state(compatibility.stored_agent_config(metadata),
                                    vocab_size=len(metadata["vocab"]["names"]),
                                    image_size=int(metadata["image_size"]))
  target = _restore_target(state_template, shardings)
  differences = _state_differences(workdir, step, target)
  if differences:
    raise ValueError(f"checkpoint {step} in {checkpoint_dir(workdir)} does not match the state "
                     f"template (was it written by another agent config?): {len(differences)} "
                     f"array(s) differ: " + "; ".join(differences[:5]))
  # The stored structure fits the template (or cannot be read): whatever fails now is the files.
  with _manager(workdir, for_reading=True) as manager, orbax_errors.operation(
      lambda error: isinstance(error, DamagedCheckpointError)):
    try:
      restored = manager.restore(step, args=ocp.args.Composite(
          state=ocp.args.StandardRestore(target), data_state=ocp.args.JsonRestore()))
    except _READ_ERRORS as error:
      raise DamagedCheckpointError(workdir, step, error) from error
  return restored.state, metadata, restored.data_state["data_state"]


def _leaf_name(path) -> str:
  """A pytree path as orbax names the stored arrays: "opt_states.critic.0.mu.dense0.kernel"."""
  parts = []
  for entry in path:
    for field in ("key", "name", "idx"):  # DictKey / FlattenedIndexKey, GetAttrKey, SequenceKey
      if hasattr(entry, field):
        parts.append(str(getattr(entry, field)))
        break
  return ".".join(parts)


def _state_differences(workdir: str, step: int, target) -> list[str]:
  """The arrays in which the stored state of checkpoint `step` and `target` differ in name or
  shape (typed PRNG keys compare as their key data, which is what orbax stores). Empty when
  orbax cannot read the stored shapes (it reads them from the array files, so damaged files
  hide them): then the restore itself tells."""
  path = os.path.join(checkpoint_dir(workdir), str(int(step)), "state")
  try:
    with ocp.StandardCheckpointer() as checkpointer:
      stored_tree = checkpointer.metadata(path).item_metadata
  except _READ_ERRORS:
    return []
  if stored_tree is None:
    return []
  stored = {_leaf_name(leaf_path): tuple(leaf.shape)
            for leaf_path, leaf in jax.tree_util.tree_leaves_with_path(stored_tree)}
  wanted = {}
  for leaf_path, leaf in jax.tree_util.tree_leaves_with_path(target):
    if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
      leaf = jax.eval_shape(jax.random.key_data, leaf)
    wanted[_leaf_name(leaf_path)] = tuple(leaf.shape)
  differences = []
  for name in sorted(set(stored) | set(wanted), key=lambda name: (name.split(".")[0] != "params",
                                                                   name)):
    if name not in stored:
      differences.append(f"{name}: absent from the checkpoint")
    elif name not in wanted:
      differences.append(f"{name}: in the checkpoint only")
    elif stored[name] != wanted[name]:
      differences.append(f"{name}: shape {wanted[name]} here, {stored[name]} in the checkpoint")
  return differences
