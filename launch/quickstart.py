r"""`make quickstart`: a small-scale PTR vs BC-finetune run on a fresh CPU machine.

  python -m launch.quickstart --workdir=runs/quickstart

Generates a small simulated bin-sort dataset, pre-trains, fine-tunes, selects and evaluates PTR
and BC finetune at a small scale, and writes <workdir>/report.md with the table, PTR's
Q-vs-time plot and a rollout GIF. It is a demonstration of the pipeline, not a result: the
GPU-scale results and their status are in the README.
"""

from absl import app, flags
from ml_collections import config_flags

from launch import common
from ptr_jax import reproduce

_CONFIG = config_flags.DEFINE_config_file(
    "config", "experiments/configs/ptr_sim.py:table,quickstart", "Table config.",
    lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", "runs/quickstart", "Where data, runs and report go.")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  common.hide_gpus_from_tensorflow()
  report = reproduce.quickstart(_CONFIG.value, _WORKDIR.value)
  print(f"wrote {report} (a small-scale run; the GPU-scale results and their status are in "
        "the README)")


if __name__ == "__main__":
  common.run(main)
