r"""Runs a whole results table (methods x seeds: pre-train, fine-tune, select, evaluate) and
writes <workdir>/report.md with a bar chart.

  python -m launch.reproduce --config=experiments/configs/ptr_sim.py:table --workdir=runs/table \
      [--config.seeds=(0,1,2) --config.methods=(ptr,bc_finetune) --config.num_episodes=100]

Re-running the same command skips finished method-seeds and resumes interrupted ones.
"""

import json

from absl import app, flags
from ml_collections import config_flags

from ptr_jax import reproduce, train

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Table config, e.g. experiments/configs/ptr_sim.py:table", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Directory of the table's runs and report.",
                               required=True)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  train.hide_gpus_from_tensorflow()
  for row in reproduce.run_table(_CONFIG.value, _WORKDIR.value):
    print(json.dumps(row))


if __name__ == "__main__":
  flags.mark_flags_as_required(["config"])
  app.run(main)
