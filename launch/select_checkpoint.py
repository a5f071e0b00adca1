r"""Scores every checkpoint of a run on held-out target trajectories and selects one.

  python -m launch.select_checkpoint --config=experiments/configs/ptr_sim.py:ptr \
      --workdir=runs/ptr_s0

The score is the mean Spearman rank correlation of min_i Q_i(s_t, a_t) with t over the held-out
target episodes (`ptr_jax.selection`); BC runs, which have no critic, score minus the held-out
action MSE of their policy (config.selection.bc_metric: heldout_action_mse, or last). Reads
<workdir>/finetune (else <workdir>/pretrain) and writes selection.json and q_curves.png (BC:
action_mse.png) there; prints the selected step and its score.
"""

import json

from launch import common
from ptr_jax import selection

_CONFIG, _WORKDIR = common.experiment_flags(
    "Experiment config file, e.g. experiments/configs/ptr_sim.py:ptr",
    "Experiment directory of the run to select from.")


def main(argv):
  common.start(argv, _CONFIG.value)
  record = selection.run(_CONFIG.value, _WORKDIR.value)
  print(json.dumps({"selected_step": record["selected_step"],
                    "selected_score": record["selected_score"]}))


if __name__ == "__main__":
  common.run(main)
