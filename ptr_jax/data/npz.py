"""Episode files in .npz form, read so that damage is reported as a validation problem.

The simulated datasets are single .npz files (`envs.generation.save_episodes`: for the i-th
episode the members "<i>/images/<camera>.npy", "<i>/states.npy" and "<i>/actions.npy", plus
"meta.npy"). A truncated file, or one with a flipped bit, makes numpy raise zipfile's
BadZipFile ("Bad CRC-32 for file '1/images/image_0.npy'") or a ValueError from inside np.load,
naming neither the dataset file nor the episode. `load_checked` wraps the reader: on a read
error it scans the file member by member (`npz_problems`: the zip directory, then every member
read in full, which checks its CRC, and parsed as .npy) and raises DataValidationError naming
the file, the damaged member and the position of its episode in the file.
`launch.validate_data --npz_path` prints the same problems (`report`), so the trainer's refusal
and the validator's output agree.
"""

from __future__ import annotations

import pickle
import re
import zipfile
import zlib
from typing import Callable, Sequence

import numpy as np

from ptr_jax.data import index as index_lib
from ptr_jax.data import metadata, validate
from ptr_jax.data.episode import Episode
from ptr_jax.types import ActionBounds

# What numpy and zipfile raise for a damaged .npz (a CRC mismatch is a BadZipFile, a mangled
# .npy header a ValueError, a short member an EOFError or a zlib.error).
READ_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError,
               pickle.UnpicklingError)
Loader = Callable[[str], Sequence[Episode]]


def npz_problems(path: str) -> list[str]:
  """Every damaged part of an .npz file, each naming the file (empty when all reads succeed)."""
  try:
    archive = zipfile.ZipFile(path)
  except (zipfile.BadZipFile, OSError) as error:
    return [f"{path}: not a readable .npz file ({_describe(error)}): it is truncated or was not "
            "written completely; regenerate it (python -m launch.generate_data)"]
  problems = []
  with archive:
    for member in archive.infolist():
      try:
        with archive.open(member) as file:
          np.lib.format.read_array(file, allow_pickle=False)
      except READ_ERRORS as error:
        problems.append(f"{path}: member {member.filename} ({_member_owner(member.filename)}) is "
                        f"damaged ({_describe(error)}); regenerate the file "
                        "(python -m launch.generate_data)")
  return problems


def load_checked(path: str, loader: Loader) -> list[Episode]:
  """loader(path), with any read error turned into DataValidationError naming the file and the
  damaged episodes (the message `report(path, loader).format_problems()` gives)."""
  try:
    return list(loader(path))
  except READ_ERRORS as error:
    problems = npz_problems(path) or [f"{path}: could not be read ({_describe(error)})"]
    raise validate.DataValidationError(
        validate.ValidationReport.failed(path, problems).format_problems()) from error


def report(path: str, loader: Loader,
           action_bounds: ActionBounds = ActionBounds()) -> validate.ValidationReport:
  """The validation report of an .npz episode file: its read errors, or, when it reads, the
  per-episode checks, counts and action statistics `launch.validate_data` prints for RLDS."""
  try:
    episodes = list(loader(path))
  except READ_ERRORS as error:
    problems = npz_problems(path) or [f"{path}: could not be read ({_describe(error)})"]
    return validate.ValidationReport.failed(path, problems)
  records, problems, actions, states = [], [], [], []
  for episode in episodes:
    length = len(episode)
    where = f"{episode.file_path} (episode_id {episode.episode_id})"
    episode_problems = validate.check_episode(where, {
        "action": episode.actions, "state": episode.states, "reward": np.zeros(length),
        "discount": np.ones(length), "is_first": np.arange(length) == 0,
        "is_last": (np.arange(length) == length - 1) & (not episode.truncated)})
    try:
      split = metadata.parse_file_path(episode.file_path).split
    except ValueError:
      split = ""  # episode_record reports the path
    records.append(index_lib.episode_record(
        split, episode.file_path, episode.episode_id, episode.language_instruction,
        length=length, cameras=tuple(sorted(episode.images)), truncated=episode.truncated,
        problems=episode_problems))
    problems += episode_problems
    if not episode_problems:
      actions.append(np.asarray(episode.actions, np.float32))
      states.append(np.asarray(episode.states, np.float32))
  return index_lib.make_report(path, records, problems, actions, states, action_bounds)


def _member_owner(member: str) -> str:
  match = re.match(r"(\d+)/", member)
  if match:
    return f"episode {match.group(1)} of the file, counting from 0"
  return "the episode list" if member == "meta.npy" else "no episode"


def _describe(error: BaseException) -> str:
  return f"{type(error).__name__}: {str(error).strip()[:200]}"
