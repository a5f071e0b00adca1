"""Parsing bridge source paths and normalising scene and task names (pure Python).

Bridge's `episode_metadata/file_path` is the path of the numpy file the episode was converted
from. The segments after "numpy_256/" (or "scripted_numpy_256/") follow one of two layouts:

  v2  <collection>/<scene>/<task>/<run>/<split>/out.npy
      "bridge_data_v2/datacol2_toykitchen7/drawer_pnp/01/train/out.npy"; also the icra, rss and
      flap collections, and our simulator's "ptr_sim" (whose run folder is the dataset's name).
      The run folder is numeric or a date in the published data.
  v1  bridge_data_v1/<institution>/<scene>/<task>/<split>/out.npy
      "bridge_data_v1/berkeley/toykitchen1/put_corn_in_pot/train/out.npy": a two-folder
      collection and no run folder.

The layout is told from the collection ("bridge_data_v1" opens a v1 path), not from counting
folders from the end: both layouts have five folders, and reading v1 as v2 would take
"berkeley" for the scene and the scene for the task.
"""

from __future__ import annotations

import dataclasses
import re

PATH_MARKERS = ("scripted_numpy_256/", "numpy_256/")
V1_COLLECTION = "bridge_data_v1"
# The simulator's collections: "ptr_sim" (the first scene) and "ptr_sim_v<scene version>".
SIM_COLLECTION = "ptr_sim"
SIM_COLLECTION_PREFIX = f"{SIM_COLLECTION}_v"
LAYOUTS = {
    "v2": ".../numpy_256/<collection>/<scene>/<task>/<run>/<split>/<file> (BridgeData V2, "
          "icra, rss, flap, the simulator)",
    "v1": ".../numpy_256/bridge_data_v1/<institution>/<scene>/<task>/<split>/<file> "
          "(BridgeData V1)",
}

# Collection prefixes and room/setup suffixes that bridge glues onto scene folder names. Removing
# them makes every variant of a physical scene ("datacol1_toykitchen6", "toykitchen6_room8052")
# normalise to the same name ("toykitchen6"), which is what "held-out toykitchen 6" means.
SCENE_PREFIX_PATTERN = r"(?:datacol\d+|deepthought|minsky)_"
SCENE_SUFFIX_PATTERN = r"_(?:room\d+|bww|white_tray)"


@dataclasses.dataclass(frozen=True)
class SourcePath:
  """The parsed directory segments of a bridge file_path (all strings, as stored).

  layout: "v1" or "v2" (see the module docstring); run: "" for v1 paths, which have none.
  """

  layout: str
  collection: str
  scene_folder: str
  task_folder: str
  run: str
  split: str


def parse_file_path(file_path: str) -> SourcePath:
  """Split a bridge file_path into its layout's collection/scene/task/run/split.

  Raises ValueError, quoting the path and the known layouts, for any other layout.
  """
  for marker in PATH_MARKERS:
    position = file_path.find(marker)
    if position >= 0:
      tail = file_path[position + len(marker):]
      break
  else:
    raise ValueError(_unknown_layout(file_path, f"no {' or '.join(PATH_MARKERS)} segment"))
  segments = [segment for segment in tail.split("/") if segment]
  if segments and "." in segments[-1]:
    segments = segments[:-1]  # the file name ("out.npy")
  if segments and segments[0] == V1_COLLECTION:
    if len(segments) != 5:
      raise ValueError(_unknown_layout(
          file_path, f"a {V1_COLLECTION} path needs 5 folders after the numpy_256 segment, "
          f"got {len(segments)} {segments}"))
    return SourcePath("v1", "/".join(segments[:2]), segments[2], segments[3], "", segments[4])
  if len(segments) != 5:
    raise ValueError(_unknown_layout(
        file_path, f"expected 5 folders after the numpy_256 segment, got {len(segments)} "
        f"{segments}"))
  return SourcePath("v2", *segments)


def _unknown_layout(file_path: str, reason: str) -> str:
  known = "; ".join(f"{name}: '{pattern}'" for name, pattern in LAYOUTS.items())
  return f"file_path {file_path!r}: {reason}; the known layouts are {known}"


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


def scene_version_of(file_path: str) -> int | None:
  """The scene version of a simulated episode from its file_path's collection ("ptr_sim_v4" ->
  4, the first scene's "ptr_sim" -> 1); None for an episode that is not simulated."""
  collection = parse_file_path(file_path).collection
  if collection == SIM_COLLECTION:
    return 1
  suffix = collection.removeprefix(SIM_COLLECTION_PREFIX)
  return int(suffix) if suffix != collection and suffix.isdigit() else None


def is_simulated(file_path: str) -> bool:
  """Whether an episode's file_path names one of the simulator's collections
  (`scene_version_of`); False for a path in no known layout."""
  try:
    return scene_version_of(file_path) is not None
  except ValueError:
    return False
