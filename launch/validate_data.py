"""Validate an RLDS dataset in the bridge layout and print what it holds.

  python -m launch.validate_data --data_dir=DIR --dataset=NAME [--json]
      [--action_low=-0.05,-0.05,-0.05,-0.25,-0.25,-0.25,0 --action_high=...]

Prints the number of episodes and steps, the normalised scenes, the tasks, the cameras holding
real images, the action and state ranges, and every problem found (each with the episode's
file_path and step index). --json prints one JSON object instead (keys episodes, steps, scenes,
tasks, cameras, problems, plus the ranges). Exit status 1 when there are problems. The metadata
index built on the way is cached beside the data (ptr_metadata_index.json), which the trainer
reuses to run the same checks (with the bounds of the training config's data.action_low /
data.action_high, which --action_low / --action_high should match; default: the WidowX 250's).
"""

import json
import sys

from absl import app, flags

from ptr_jax.data import index as index_lib
from ptr_jax.data import layout
from ptr_jax.data.episode import ACTION_DIMS
from ptr_jax.types import ActionBounds

_DATA_DIR = flags.DEFINE_string("data_dir", None, "TFDS data directory holding the dataset.",
                                required=True)
_DATASET = flags.DEFINE_string("dataset", None, "Dataset name, e.g. bridge_dataset.", required=True)
_VERSION = flags.DEFINE_string("version", None, "Dataset version (default: the newest).")
_IMAGE_SIZE = flags.DEFINE_integer("image_size", layout.BRIDGE_IMAGE_SIZE,
                                   "Stored frame size the layout must have (bridge: 256).")
_JSON = flags.DEFINE_bool("json", False, "Print one JSON object instead of text.")
_REBUILD_INDEX = flags.DEFINE_bool("rebuild_index", False, "Ignore a cached metadata index.")
_INDEX_PATH = flags.DEFINE_string("index_path", None,
                                  "Where to cache the index (default: beside the data).")
_NUM_THREADS = flags.DEFINE_integer("num_threads", 2, "tf.data threads for the scan.")
_ACTION_LOW = flags.DEFINE_list("action_low", [str(v) for v in ActionBounds().low],
                                f"{ACTION_DIMS} raw lower action bounds (default: WidowX 250).")
_ACTION_HIGH = flags.DEFINE_list("action_high", [str(v) for v in ActionBounds().high],
                                 f"{ACTION_DIMS} raw upper action bounds (default: WidowX 250).")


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
  del argv
  index = index_lib.load_index(_DATA_DIR.value, _DATASET.value, version=_VERSION.value,
                               image_size=_IMAGE_SIZE.value, index_path=_INDEX_PATH.value,
                               rebuild=_REBUILD_INDEX.value, num_threads=_NUM_THREADS.value,
                               action_bounds=action_bounds(_ACTION_LOW.value, _ACTION_HIGH.value),
                               require_valid=False)
  report = index.report
  print(json.dumps(report.to_json()) if _JSON.value else report.format_text())
  sys.exit(0 if report.ok else 1)


if __name__ == "__main__":
  app.run(main)
