r"""Runs a whole results table (methods x seeds: pre-train, fine-tune, select, evaluate) and
writes <workdir>/report.md with a bar chart.

  python -m launch.reproduce --config=experiments/configs/ptr_sim.py:table --workdir=runs/table \
      [--config.seeds=(0,1,2) --config.methods=(ptr,bc_finetune) --config.num_episodes=100]

Re-running the same command skips finished method-seeds and resumes interrupted ones.
"""

import json

from absl import app

from launch import common
from ptr_jax import reproduce

_CONFIG, _WORKDIR = common.experiment_flags(
    "Table config, e.g. experiments/configs/ptr_sim.py:table",
    "Directory of the table's runs and report.")


def main(argv):
  common.start(argv, _CONFIG.value)
  for row in reproduce.run_table(_CONFIG.value, _WORKDIR.value):
    print(json.dumps(row))


if __name__ == "__main__":
  app.run(main)
