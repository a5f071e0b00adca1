"""Validate an RLDS dataset in the bridge layout and print what it holds.

  python -m launch.validate_data --data_dir=DIR --dataset=NAME [--json]

Prints the number of episodes and steps, the normalised scenes, the tasks, the cameras holding
real images, the action and state ranges, and every problem found (each with the episode's
file_path and step index). --json prints one JSON object instead (keys episodes, steps, scenes,
tasks, cameras, problems, plus the ranges). Exit status 1 when there are problems. The metadata
index built on the way is cached beside the data (ptr_metadata_index.json), which the trainer
reuses to run the same checks.
"""

import json
import sys

from absl import app, flags

from ptr_jax.data import index as index_lib
from ptr_jax.data import layout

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


def main(argv):
  del argv
  index = index_lib.load_index(_DATA_DIR.value, _DATASET.value, version=_VERSION.value,
                               image_size=_IMAGE_SIZE.value, index_path=_INDEX_PATH.value,
                               rebuild=_REBUILD_INDEX.value, num_threads=_NUM_THREADS.value,
                               require_valid=False)
  report = index.report
  print(json.dumps(report.to_json()) if _JSON.value else report.format_text())
  sys.exit(0 if report.ok else 1)


if __name__ == "__main__":
  app.run(main)
