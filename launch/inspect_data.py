r"""Show what an experiment config's data selects, before any training.

  python -m launch.inspect_data --config=experiments/configs/ptr_bridge.py:ptr \
      --config.data.prior_path=/data/tfds/bridge_dataset \
      --config.data.target_path=/data/tfds/my_toykitchen6_targets

For the prior, the target and the held-out episodes (data.heldout_path, else
data.heldout_fraction of the target) it prints the dataset, the filter, how many episodes and
steps it selects (and how many are truncated), and a per-scene and per-task table, then the
action normalisation bounds and how many steps they clip. It exits with status 1, listing the
problems, for what training would refuse with the same message: a filter that selects no
episode, target or held-out episodes that are also prior episodes, held-out episodes that are
also target episodes, or a dataset that fails validation. RLDS data configs only (for an .npz
file: launch.validate_data --npz_path).
"""

import sys

from absl import app
from ml_collections import config_flags

from ptr_jax.data import plan as plan_lib
from ptr_jax.data import validate

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Experiment config, e.g. experiments/configs/ptr_bridge.py:ptr, with "
    "--config.data.prior_path=... overrides.", lock_config=True)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  if _CONFIG.value is None:
    raise app.UsageError("--config is required (e.g. experiments/configs/ptr_bridge.py:ptr)")
  data_config = _CONFIG.value.data
  if data_config.get("format") != "rlds":
    raise app.UsageError(f"launch.inspect_data reads RLDS data configs; data.format is "
                         f"{data_config.get('format')!r} (validate an .npz file with "
                         "launch.validate_data --npz_path)")
  if not (data_config.get("prior_path") or data_config.get("target_path")):
    raise app.UsageError("the config names no data: set --config.data.prior_path and/or "
                         "--config.data.target_path ('<tfds data_dir>/<name>')")
  try:
    data_plan = plan_lib.make_plan(data_config)
  except (validate.DataValidationError, FileNotFoundError) as error:
    print(error, file=sys.stderr)
    sys.exit(1)
  print(data_plan.format_text())
  sys.exit(1 if data_plan.problems else 0)


if __name__ == "__main__":
  app.run(main)
