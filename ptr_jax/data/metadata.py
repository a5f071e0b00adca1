"""Parsing bridge source paths and normalising scene and task names (pure Python).

Bridge's `episode_metadata/file_path` is the path of the numpy file the episode was converted
from, e.g. ".../numpy_256/bridge_data_v2/datacol2_toykitchen7/drawer_pnp/01/train/out.npy". The
segments after "numpy_256/" (or "scripted_numpy_256/") are <collection...>/<scene>/<task>/<run>/
<split>; collections can span several segments ("bridge_data_v1/berkeley"), so the last four
directories are read from the end.
"""

from __future__ import annotations

import dataclasses
import re

PATH_MARKERS = ("scripted_numpy_256/", "numpy_256/")

# Collection prefixes and room/setup suffixes that bridge glues onto scene folder names. Removing
# them makes every variant of a physical scene ("datacol1_toykitchen6", "toykitchen6_room8052")
# normalise to the same name ("toykitchen6"), which is what "held-out toykitchen 6" means.
SCENE_PREFIX_PATTERN = r"(?:datacol\d+|deepthought|minsky)_"
SCENE_SUFFIX_PATTERN = r"_(?:room\d+|bww|white_tray)"


@dataclasses.dataclass(frozen=True)
class SourcePath:
  """The parsed directory segments of a bridge file_path (all strings, as stored)."""

  collection: str
  scene_folder: str
  task_folder: str
  run: str
  split: str


def parse_file_path(file_path: str) -> SourcePath:
  """Split a bridge file_path into collection/scene/task/run/split.

  Raises ValueError when the path has no numpy_256 marker or fewer than five directories after it.
  """
  for marker in PATH_MARKERS:
    position = file_path.find(marker)
    if position >= 0:
      tail = file_path[position + len(marker):]
      break
  else:
    raise ValueError(f"file_path {file_path!r}: no {' or '.join(PATH_MARKERS)} segment; expected "
                     "'.../numpy_256/<collection>/<scene>/<task>/<run>/<split>/<file>'")
  segments = [segment for segment in tail.split("/") if segment]
  if segments and "." in segments[-1]:
    segments = segments[:-1]  # the file name ("out.npy")
  if len(segments) < 5:
    raise ValueError(f"file_path {file_path!r}: expected <collection>/<scene>/<task>/<run>/<split> "
                     f"after the numpy_256 segment, got {len(segments)} directories {segments}")
  return SourcePath(collection="/".join(segments[:-4]), scene_folder=segments[-4],
                    task_folder=segments[-3], run=segments[-2], split=segments[-1])


def normalize_scene(scene_folder: str, prefix_pattern: str = SCENE_PREFIX_PATTERN,
                    suffix_pattern: str = SCENE_SUFFIX_PATTERN) -> str:
  """Scene folder -> physical scene: lower-case, collection prefixes and setup suffixes removed.

  "datacol1_toykitchen6", "toykitchen6_room8052" and "deepthought_toykitchen6_bww" all give
  "toykitchen6". Prefixes and suffixes are removed repeatedly, but never down to an empty name.
  """
  scene = scene_folder.strip().lower()
  while True:
    stripped = re.sub(f"^{prefix_pattern}", "", scene)
    stripped = re.sub(f"{suffix_pattern}$", "", stripped)
    if stripped == scene or not stripped:
      return scene
    scene = stripped


def normalize_task(instruction: str, task_folder: str = "") -> str:
  """The task name of an episode: its normalised instruction, else its normalised task folder.

  Normalising lower-cases, turns underscores into spaces, drops punctuation other than
  apostrophes and hyphens, and collapses whitespace: "Put the spoon in the pot." ->
  "put the spoon in the pot"; an empty instruction with folder "put_spoon_in_pot" ->
  "put spoon in pot". Raises ValueError when both are empty.
  """
  for text in (instruction, task_folder):
    task = re.sub(r"[^a-z0-9'\- ]+", " ", text.lower().replace("_", " "))
    task = " ".join(task.split())
    if task:
      return task
  raise ValueError("normalize_task: both the instruction and the task folder are empty")
