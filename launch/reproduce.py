r"""Runs a whole results table (methods x seeds: pre-train, fine-tune, select, evaluate) and
writes <workdir>/report.md with a bar chart.

  python -m launch.reproduce --config=experiments/configs/ptr_sim.py:table --workdir=runs/table \
      [--config.seeds="(0,1,2)" --config.methods=ptr,bc_finetune --config.num_episodes=100]

Re-running the same command skips finished method-seeds and resumes interrupted ones;
--report_only trains nothing and reports the finished ones (runs copied from other machines).
"""

import json
import math

from absl import flags

from launch import common
from ptr_jax import reproduce

_CONFIG, _WORKDIR = common.experiment_flags(
    "Table config, e.g. experiments/configs/ptr_sim.py:table",
    "Directory of the table's runs and report.")


_REPORT_ONLY = flags.DEFINE_bool(
    "report_only", False, "Train nothing: write the report from the method-seeds that have "
    "finished (their run.json) and list the missing ones.")


def main(argv):
  common.start(argv, _CONFIG.value)
  if _REPORT_ONLY.value:
    rows, missing = reproduce.report_table(_CONFIG.value, _WORKDIR.value)
    if missing:
      print(json.dumps({"missing": missing}))
  else:
    rows = reproduce.run_table(_CONFIG.value, _WORKDIR.value)
  for row in rows:  # one JSON line per method; an undefined interval (one seed) is null
    print(json.dumps({key: None if isinstance(value, float) and math.isnan(value) else value
                      for key, value in row.items()}, allow_nan=False))


if __name__ == "__main__":
  common.run(main)
