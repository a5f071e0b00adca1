"""Validate a dataset in the bridge layout and print what it holds.

  python -m launch.validate_data --data_dir=DIR --dataset=NAME [--json] [--image_size=256]
      [--cache_beside_data] [--action_low=a1,...,a7 --action_high=b1,...,b7]
  python -m launch.validate_data --npz_path=FILE [--json]      # a simulated .npz dataset

Prints the episodes and steps, the file_path layouts (BridgeData V1 / V2), a per-scene and a
per-task table of episodes and steps, the cameras holding real images, one line on truncated
episodes (no is_last step), per-dimension action statistics (min, 1st / 99th percentile, max,
std) with how many steps each normalisation's bounds clip (the dataset's own percentiles, the
WidowX 250's, and --action_low / --action_high when given), the state range, and every problem
(each with the episode's file_path and step, or the damaged file). Action magnitudes are never
problems. --json prints one JSON object instead (keys episodes, steps, layouts, scenes, tasks,
scene_counts, task_counts, cameras, truncated, action_statistics, problems, ...). Exit status 1
when there are problems.

The metadata index built on the way is cached in the user cache (~/.cache/ptr_jax/index, or
$XDG_CACHE_HOME), or beside the data with --cache_beside_data; nothing else is written. The
trainer reuses it, runs the same checks and refuses bad data with the same message.
"""

import json
import sys

from absl import app, flags

from ptr_jax.data import index as index_lib
from ptr_jax.data import layout
from ptr_jax.data.episode import ACTION_DIMS
from ptr_jax.types import ActionBounds

_DATA_DIR = flags.DEFINE_string("data_dir", None, "TFDS data directory holding the dataset.")
_DATASET = flags.DEFINE_string("dataset", None, "Dataset name, e.g. bridge_dataset.")
_NPZ_PATH = flags.DEFINE_string("npz_path", None,
                                "An .npz episode file (launch.generate_data --format=npz) "
                                "instead of an RLDS dataset.")
_VERSION = flags.DEFINE_string("version", None, "Dataset version (default: the newest).")
_IMAGE_SIZE = flags.DEFINE_integer("image_size", layout.BRIDGE_IMAGE_SIZE,
                                   "Stored frame size the layout must have (bridge: 256).")
_JSON = flags.DEFINE_bool("json", False, "Print one JSON object instead of text.")
_REBUILD_INDEX = flags.DEFINE_bool("rebuild_index", False, "Ignore a cached metadata index.")
_INDEX_PATH = flags.DEFINE_string("index_path", None, "Where to cache the index (default: the "
                                  "user cache, or beside the data with --cache_beside_data).")
_CACHE_BESIDE_DATA = flags.DEFINE_bool(
    "cache_beside_data", False, "Write the index (and its action statistics) into the dataset's "
    "version folder, for every user of a shared copy; nothing else is written there.")
_NUM_THREADS = flags.DEFINE_integer("num_threads", 2, "tf.data threads for the scan.")
_ACTION_LOW = flags.DEFINE_list("action_low", [str(v) for v in ActionBounds().low],
                                f"{ACTION_DIMS} raw lower bounds whose clipped steps are counted "
                                "(default: WidowX 250).")
_ACTION_HIGH = flags.DEFINE_list("action_high", [str(v) for v in ActionBounds().high],
                                 f"{ACTION_DIMS} raw upper bounds whose clipped steps are "
                                 "counted (default: WidowX 250).")


def action_bounds(low: list[str], high: list[str]) -> ActionBounds:
  """ActionBounds from the flags' comma-separated values, with a usage error when malformed."""
  try:
    values = [tuple(float(value) for value in side) for side in (low, high)]
  except ValueError as error:
    raise app.UsageError(f"--action_low/--action_high must be numbers: {error}") from None
  if any(len(side) != ACTION_DIMS for side in values):
    raise app.UsageError(f"--action_low/--action_high need {ACTION_DIMS} values each, got "
                         f"{len(values[0])} and {len(values[1])}")
  try:
    return ActionBounds(*values)
  except ValueError as error:
    raise app.UsageError(str(error)) from None


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  bounds = action_bounds(_ACTION_LOW.value, _ACTION_HIGH.value)
  if _NPZ_PATH.value:
    if _DATA_DIR.value or _DATASET.value:
      raise app.UsageError("give either --npz_path or --data_dir and --dataset, not both")
    from envs.generation import load_episodes  # pylint: disable=import-outside-toplevel
    from ptr_jax.data import npz  # pylint: disable=import-outside-toplevel
    report = npz.report(_NPZ_PATH.value, load_episodes, bounds)
  else:
    if not (_DATA_DIR.value and _DATASET.value):
      raise app.UsageError("give --data_dir and --dataset (an RLDS dataset) or --npz_path")
    report = index_lib.load_index(
        _DATA_DIR.value, _DATASET.value, version=_VERSION.value, image_size=_IMAGE_SIZE.value,
        index_path=_INDEX_PATH.value, cache_beside_data=_CACHE_BESIDE_DATA.value,
        rebuild=_REBUILD_INDEX.value, num_threads=_NUM_THREADS.value, action_bounds=bounds,
        require_valid=False).report
  print(json.dumps(report.to_json()) if _JSON.value else report.format_text())
  sys.exit(0 if report.ok else 1)


if __name__ == "__main__":
  app.run(main)
