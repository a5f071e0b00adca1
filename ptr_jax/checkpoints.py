"""Orbax checkpoints of the full `AgentState`, self-describing and exactly resumable.

A checkpoint directory (`<workdir>/checkpoints/<step>/`) holds three orbax items:
  state       the whole AgentState (params, batch statistics, targets, optimiser states, frozen
              variables, rng, step), written by `StandardSave`;
  metadata    JSON: what the state means and what it was trained on (see `REQUIRED_METADATA`);
  data_state  JSON: the data sampler state (`BatchMixer.get_state()`), so a resumed run draws the
              very batches the interrupted run would have drawn.

Orbax writes every step to a temporary directory and renames it only once all items are on disk,
so a run killed mid-save leaves the previous checkpoint as the latest one; older checkpoints are
deleted only after a newer save succeeded.

Faults. `save` refuses to start a checkpoint that the filesystem has no room for, and a disk that
fills during a save ends in one `CheckpointSpaceError` naming the path and the space needed, its
partial files removed. A checkpoint whose files cannot be read raises `DamagedCheckpointError`
(`resume` moves it aside and resumes from the newest intact one); a state that does not fit the
template still raises ValueError naming the leaves, since that is a config or code mismatch.

    checkpoints.save(workdir, state, step=100, metadata=meta, data_state=mixer.get_state())
    state, meta, data_state = checkpoints.restore(workdir)   # latest step, template from meta
    checkpoints.check_compatible(meta, agent_config, vocab, image_size=64)  # ValueError if not
    policy = checkpoints.load_policy(workdir)                # a notebook's one call
    raw_actions = policy(images, states, "put the spoon in the pot")
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import functools
import gc
import glob
import json
import logging
import os
import re
import shutil
import sys
import time
from typing import Any, Callable, Iterable, Iterator, Mapping

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

from ptr_jax.agents import configs, get_agent
from ptr_jax.agents.common import AgentState
from ptr_jax.data.labels import resize_frames
from ptr_jax.data.metadata import normalize_task
from ptr_jax.data.vocab import TaskVocabulary
from ptr_jax.types import ActionBounds, Batch

FORMAT_VERSION = 1
CHECKPOINT_SUBDIR = "checkpoints"
# metadata keys every checkpoint must carry (`restore` rebuilds the state template from them):
#   agent_config:  the agent's ml_collections config as JSON
#   vocab:         TaskVocabulary.to_dict()
#   action_bounds: {"low": [...], "high": [...]}, raw robot units
#   image_size:    side of the square frames the networks saw
REQUIRED_METADATA = ("agent_config", "vocab", "action_bounds", "image_size")
DAMAGED_PREFIX = "damaged_"  # checkpoints/damaged_<step>: a damaged checkpoint moved aside


class DamagedCheckpointError(Exception):
  """A checkpoint whose files cannot be read (truncated, deleted or corrupted); `workdir`,
  `step` and `path` name it."""

  def __init__(self, workdir: str, step: int, cause: BaseException, hint: str = ""):
    self.workdir, self.step, self.cause = workdir, int(step), cause
    self.path = os.path.join(checkpoint_dir(workdir), str(int(step)))
    super().__init__(f"checkpoint {step} in {checkpoint_dir(workdir)} is damaged: its files "
                     f"cannot be read ({_summary(cause)})" + (f". {hint}" if hint else ""))


class CheckpointSpaceError(OSError):
  """The filesystem of a checkpoint directory has no room for the next checkpoint."""

  def __init__(self, message: str):
    super().__init__(errno.ENOSPC, message)
    self.message = message

  def __str__(self) -> str:
    return self.message


def _summary(error: BaseException) -> str:
  """An orbax or tensorstore error in one line (their messages carry kilobytes of specs)."""
  text = str(error).strip().split("\n")[0].split(" [tensorstore_spec")[0]
  return f"{type(error).__name__}: {text[:300]}"


def checkpoint_dir(workdir: str) -> str:
  """Where the orbax steps of `workdir` live."""
  return os.path.join(os.path.abspath(workdir), CHECKPOINT_SUBDIR)


def _manager(workdir: str, *, max_to_keep: int | None = None,
             for_reading: bool = False) -> ocp.CheckpointManager:
  # Synchronous saves: the caller donates the state to the next update right after `save`.
  # (orbax's read_only option only logs warnings here; readers simply never save.)
  options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=not for_reading,
                                         enable_async_checkpointing=False)
  return ocp.CheckpointManager(checkpoint_dir(workdir), options=options)


def config_to_json(config: ml_collections.ConfigDict) -> dict:
  """A ConfigDict as a plain JSON-ready dict (tuples become lists)."""
  return json.loads(config.to_json_best_effort(sort_keys=True))


def config_from_json(data: Mapping) -> ml_collections.ConfigDict:
  """The inverse of `config_to_json`; lists become tuples again (networks hash their fields)."""
  def to_tuples(value):
    if isinstance(value, Mapping):
      return {key: to_tuples(item) for key, item in value.items()}
    if isinstance(value, list):
      return tuple(to_tuples(item) for item in value)
    return value
  return ml_collections.ConfigDict(to_tuples(dict(data)))


def _with_defaults(stored: Mapping, defaults: Mapping) -> dict:
  merged = dict(defaults)
  for key, value in stored.items():
    default = defaults.get(key)
    merged[key] = (_with_defaults(value, default) if isinstance(value, Mapping)
                   and isinstance(default, Mapping) else value)
  return merged


def stored_agent_json(metadata: Mapping) -> dict:
  """A checkpoint's agent config (JSON) with every field that the library added after it was
  written at its default, which is how that older code behaved; stored fields win."""
  stored = metadata["agent_config"]
  defaults = configs.get_config(stored["kind"], stored["encoder"]["architecture"])
  return _with_defaults(stored, config_to_json(defaults))


def stored_agent_config(metadata: Mapping) -> ml_collections.ConfigDict:
  """`stored_agent_json` as a ConfigDict: the config to rebuild a checkpoint's agent with."""
  return config_from_json(stored_agent_json(metadata))


def action_bounds_to_json(bounds: ActionBounds) -> dict:
  return {"low": [float(value) for value in bounds.low],
          "high": [float(value) for value in bounds.high]}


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
         data_state: Mapping[str, Any] | None, max_to_keep: int | None = None) -> str:
  """Writes checkpoint `step` atomically and returns its directory.

  metadata: JSON-ready dict with at least `REQUIRED_METADATA`; the step and the format version
    are added. data_state: JSON-ready sampler state (None when there is none).
  max_to_keep: keep only the newest this many checkpoints (None keeps all).
  Raises CheckpointSpaceError, before writing anything, when the filesystem has less room than
  the checkpoint needs, and when it fills during the save (the partial files removed).
  """
  missing = [key for key in REQUIRED_METADATA if key not in metadata]
  if missing:
    raise ValueError(f"checkpoints.save: metadata lacks {missing}; required: "
                     f"{list(REQUIRED_METADATA)}")
  metadata = {**metadata, "step": int(step), "format_version": FORMAT_VERSION}
  if step in all_steps(workdir):
    raise ValueError(f"checkpoints.save: step {step} already exists in {checkpoint_dir(workdir)}")
  needed = _bytes_needed(workdir, state)
  if _free_bytes(checkpoint_dir(workdir)) < needed:
    raise _space_error(workdir, step, needed)
  try:
    with _manager(workdir, max_to_keep=max_to_keep) as manager, _orbax_operation(_out_of_space):
      saved = manager.save(int(step), args=ocp.args.Composite(
          state=ocp.args.StandardSave(state),
          metadata=ocp.args.JsonSave(metadata),
          data_state=ocp.args.JsonSave({"data_state": data_state})))
      manager.wait_until_finished()
  except Exception as error:  # pylint: disable=broad-except
    if not _out_of_space(error):
      raise
    for partial in glob.glob(os.path.join(checkpoint_dir(workdir), f"{int(step)}.orbax-*")):
      shutil.rmtree(partial, ignore_errors=True)  # the space it took is free again
    raise _space_error(workdir, step, needed) from error
  if not saved:
    raise RuntimeError(f"checkpoints.save: orbax declined to save step {step} in "
                       f"{checkpoint_dir(workdir)}")
  return os.path.join(checkpoint_dir(workdir), str(int(step)))


def _bytes_needed(workdir: str, state: AgentState) -> int:
  """What the next checkpoint takes on disk: the latest one's size (the same state structure),
  else the state's bytes (orbax compresses, so that is an upper bound), plus 1 MiB of JSON."""
  steps = all_steps(workdir)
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


_NO_SPACE = re.compile(r"No space left on device|Disk quota exceeded|os_error_code='(28|122)'")


def _out_of_space(error: BaseException | None) -> bool:
  """Whether `error` or an error it was raised from is ENOSPC (or EDQUOT). Tensorstore reports
  it as a ValueError whose text carries the OS error, so the text is read too."""
  seen = set()
  while error is not None and id(error) not in seen:
    seen.add(id(error))
    if isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT):
      return True
    if _NO_SPACE.search(str(error)):
      return True
    error = error.__cause__ or error.__context__
  return False


_LAST_ABORTED_CALLBACK = [0.0]  # time.monotonic() of the last aborted callback dropped


def _from_orbax(error: BaseException | None) -> bool:
  traceback = getattr(error, "__traceback__", None)
  while traceback is not None:
    if f"{os.sep}orbax{os.sep}" in traceback.tb_frame.f_code.co_filename:
      return True
    traceback = traceback.tb_next
  return False


def _silence_aborted_orbax_work() -> None:
  """Drops the echoes of a failed orbax operation, from the first orbax operation on.

  When one write or read fails, orbax closes its event loop while tensorstore still completes
  the others: each completion prints an "Event loop is closed" traceback through
  sys.unraisablehook, and each of orbax's other write tasks, when garbage-collected (at the
  latest at interpreter shutdown), logs "Task exception was never retrieved" (or
  "_GatheringFuture exception ...") with the same error. For a large state that is hundreds of tracebacks after the one error that matters (a
  full disk on the GPU table ended in 92, the cause 1,500 lines up). They carry no information
  the caller's error lacks, and the first ones arrive before orbax raises, so the hooks are
  installed before the first operation and stay (late ones arrive until the process exits).
  Nothing else is dropped: other unraisable errors and log records pass on.
  """
  previous = sys.unraisablehook
  if getattr(previous, "drops_aborted_orbax_work", False):
    return

  def hook(unraisable):
    if (isinstance(unraisable.exc_value, RuntimeError)
        and str(unraisable.exc_value) == "Event loop is closed"):
      _LAST_ABORTED_CALLBACK[0] = time.monotonic()
      return
    previous(unraisable)

  def unretrieved_orbax_task(record: logging.LogRecord) -> bool:
    return not ("exception was never retrieved" in record.getMessage()
                and record.exc_info is not None and _from_orbax(record.exc_info[1]))

  hook.drops_aborted_orbax_work = True
  sys.unraisablehook = hook
  logging.getLogger("asyncio").addFilter(unretrieved_orbax_task)


@contextlib.contextmanager
def _orbax_operation(reported: Callable[[BaseException], bool]) -> Iterator[None]:
  """Holds back orbax's error log records during an orbax operation. If it fails, waits until
  tensorstore's aborted reads and writes have drained (no callback for 0.5 s, at most 10 s), so
  that nothing prints after the caller's error. The records are logged, except for a failure
  that `reported(error)` says the caller reports itself (orbax's threads log it once each)."""
  _silence_aborted_orbax_work()
  held: list[logging.LogRecord] = []

  def hold_errors(record: logging.LogRecord) -> bool:
    if record.levelno >= logging.ERROR:
      held.append(record)
      return False
    return True

  logger = logging.getLogger("absl")  # orbax logs through absl
  logger.addFilter(hold_errors)
  try:
    yield
  except Exception as error:
    _LAST_ABORTED_CALLBACK[0] = deadline = time.monotonic()
    while time.monotonic() < min(deadline + 10.0, _LAST_ABORTED_CALLBACK[0] + 0.5):
      time.sleep(0.05)
    gc.collect()  # orbax's abandoned tasks: their "never retrieved" logs now, not at exit
    if reported(error):
      held.clear()
    raise
  finally:
    logger.removeFilter(hold_errors)
    for record in held:
      logger.handle(record)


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
    state_template = abstract_state(stored_agent_config(metadata),
                                    vocab_size=len(metadata["vocab"]["names"]),
                                    image_size=int(metadata["image_size"]))
  target = _restore_target(state_template, shardings)
  differences = _state_differences(workdir, step, target)
  if differences:
    raise ValueError(f"checkpoint {step} in {checkpoint_dir(workdir)} does not match the state "
                     f"template (was it written by another agent config?): {len(differences)} "
                     f"array(s) differ: " + "; ".join(differences[:5]))
  # The stored structure fits the template (or cannot be read): whatever fails now is the files.
  with _manager(workdir, for_reading=True) as manager, _orbax_operation(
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


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
  if isinstance(tree, Mapping):
    flat = {}
    for key, value in tree.items():
      flat.update(_flatten(value, f"{prefix}{key}."))
    return flat or {prefix.rstrip("."): {}}
  return {prefix.rstrip("."): tree}


def config_differences(here: Mapping, stored: Mapping, ignore: Iterable[str] = ()) -> list[str]:
  """Dotted keys whose values differ between two JSON config dicts, formatted for a message.

  ignore: dotted keys (or prefixes ending in ".") that may differ.
  A key that only `here` has, set to None, matches: an optional field (a placeholder) added to
  the configs after the checkpoint was written is unset there, as the older code behaved.
  """
  ignore = tuple(ignore)
  flat_here, flat_stored = _flatten(here), _flatten(stored)
  differences = []
  for key in sorted(set(flat_here) | set(flat_stored)):
    if any(key == skip or (skip.endswith(".") and key.startswith(skip)) for skip in ignore):
      continue
    missing = "<absent>"
    mine, theirs = flat_here.get(key, missing), flat_stored.get(key, missing)
    if mine != theirs and not (mine is None and theirs is missing):
      differences.append(f"{key}: {mine!r} here, {theirs!r} in the checkpoint")
  return differences


def check_compatible(metadata: Mapping, config, vocab: TaskVocabulary, *,
                     action_bounds: ActionBounds | None = None, image_size: int | None = None,
                     dataset_fingerprint: Mapping[str, str] | None = None,
                     exact_vocab: bool = False, experiment_config=None,
                     experiment_ignore: Iterable[str] = ()) -> None:
  """Raises ValueError naming the first mismatched field unless the checkpoint fits this run.

  config: the agent config; it must equal the checkpoint's exactly (networks, losses and
    optimisers all shape the saved state), a field added to the library since then counting as
    its default (`stored_agent_json`).
  vocab: must extend the checkpoint's vocabulary (same slots; only reserved placeholders may be
    bound); with exact_vocab (resuming), it must be the same vocabulary, aliases included.
  action_bounds, image_size: compared when given.
  dataset_fingerprint: {"prior": ..., "target": ...}; each given entry must match (resuming).
  experiment_config: the whole experiment config, compared except `experiment_ignore` keys.
  """
  where = f"checkpoint step {metadata.get('step', '?')}"
  differences = config_differences(config_to_json(config), stored_agent_json(metadata))
  if differences:
    raise ValueError(f"agent config mismatch with {where} ({len(differences)} field(s)): "
                     + "; ".join(f"agent.{difference}" for difference in differences))
  stored_vocab = TaskVocabulary.from_dict(metadata["vocab"])
  vocab.check_compatible(stored_vocab)
  if exact_vocab and vocab != stored_vocab:
    raise ValueError(f"task vocabulary mismatch with {where}: {vocab.to_dict()} here, "
                     f"{stored_vocab.to_dict()} in the checkpoint")
  bounds = None if action_bounds is None else action_bounds_to_json(action_bounds)
  if bounds is not None and bounds != metadata["action_bounds"]:
    raise ValueError(f"action_bounds mismatch with {where}: {bounds} here, "
                     f"{metadata['action_bounds']} in the checkpoint")
  if image_size is not None and int(image_size) != int(metadata["image_size"]):
    raise ValueError(f"image_size mismatch with {where}: {image_size} here, "
                     f"{metadata['image_size']} in the checkpoint")
  stored_fingerprints = metadata.get("dataset_fingerprint") or {}
  for role, fingerprint in (dataset_fingerprint or {}).items():
    if fingerprint != stored_fingerprints.get(role):
      raise ValueError(f"dataset_fingerprint mismatch with {where}: the {role} data is "
                       f"{fingerprint} here, {stored_fingerprints.get(role)} in the checkpoint "
                       "(a resumed run must read the same data)")
  if experiment_config is not None:
    differences = config_differences(config_to_json(experiment_config),
                                     metadata.get("config", {}), experiment_ignore)
    if differences:
      raise ValueError(f"config mismatch with {where} ({len(differences)} field(s)): "
                       + "; ".join(differences))


@functools.lru_cache(maxsize=None)
def _compiled_sample_actions(config_json: str, deterministic: bool):
  config = config_from_json(json.loads(config_json))
  return jax.jit(functools.partial(get_agent(config.kind).sample_actions, config=config,
                                   deterministic=deterministic))


@dataclasses.dataclass(frozen=True)
class Policy:
  """A restored policy: raw observations and task names in, raw robot actions out.

  Call it with images (B, H, W, 3) uint8 (resized to `image_size` when H, W differ), states
  (B, 7) float32 and tasks (one task name for the whole batch, or B names, aliases included);
  it returns (B, A) float32 actions in robot units (`action_bounds`). deterministic=True gives
  the mean action (tanh(mean) for PTR), as PTR evaluates; False samples and needs `rng`.
  """

  state: AgentState
  agent_config: ml_collections.ConfigDict
  vocab: TaskVocabulary
  action_bounds: ActionBounds
  image_size: int
  step: int
  metadata: dict

  def __call__(self, images, states, tasks, *, rng=None, deterministic: bool = True) -> np.ndarray:
    normalized = self.normalized_actions(images, states, tasks, rng=rng,
                                         deterministic=deterministic)
    return self.action_bounds.unnormalize(normalized)

  def normalized_actions(self, images, states, tasks, *, rng=None,
                         deterministic: bool = True) -> np.ndarray:
    """The same actions in [-1, 1]^A, as the networks produce them (what `envs.evaluate` takes).
    Task names are looked up as given, else normalised like dataset instructions."""
    images = np.asarray(images)
    if images.ndim != 4:
      raise ValueError(f"Policy: expected (B, H, W, 3) uint8 images, got shape {images.shape}")
    images = resize_frames(images, self.image_size)
    batch_size = images.shape[0]
    names = [tasks] * batch_size if isinstance(tasks, str) else list(tasks)
    if len(names) != batch_size:
      raise ValueError(f"Policy: {len(names)} task names for {batch_size} images")
    one_hot = self.vocab.one_hot(self.vocab.ids(
        name if name in self.vocab else normalize_task(name) for name in names))
    if not deterministic and rng is None:
      raise ValueError("Policy(deterministic=False) needs an rng key")
    sample = _compiled_sample_actions(self.agent_config.to_json_best_effort(sort_keys=True),
                                      deterministic)
    extra = () if deterministic else (rng,)
    actions = sample(self.state, images, np.asarray(states, np.float32), one_hot, *extra)
    return np.asarray(jax.device_get(actions), np.float32)


def load_policy(workdir: str, *, step: int | None = None) -> Policy:
  """The policy of checkpoint `step` (default: the latest) of a phase workdir, e.g.
  `load_policy("runs/ptr_s0/finetune", step=selection_record["selected_step"])`."""
  state, metadata, _ = restore(workdir, step=step)
  bounds = metadata["action_bounds"]
  return Policy(state=state, agent_config=stored_agent_config(metadata),
                vocab=TaskVocabulary.from_dict(metadata["vocab"]),
                action_bounds=ActionBounds(tuple(bounds["low"]), tuple(bounds["high"])),
                image_size=int(metadata["image_size"]), step=int(metadata["step"]),
                metadata=metadata)
