r"""Evaluates a run's selected checkpoint in the simulator (success rate with a 95% interval).

  python -m launch.evaluate --config=experiments/configs/ptr_sim.py:ptr --workdir=runs/ptr_s0 \
      [--config.eval.num_episodes=100 --config.eval.backend=mjx]

Uses the checkpoint that launch.select_checkpoint chose (else the last one) of <workdir>/finetune
(else <workdir>/pretrain); writes eval.json (the full record) and rollout GIFs there and prints
its summary (method, suite, seed, step, selection score, success rate).
"""

import json

from launch import common
from ptr_jax import evaluation

_CONFIG, _WORKDIR = common.experiment_flags(
    "Experiment config file, e.g. experiments/configs/ptr_sim.py:ptr",
    "Experiment directory of the run to evaluate.")


def main(argv):
  common.start(argv, _CONFIG.value)
  record = evaluation.run(_CONFIG.value, _WORKDIR.value)
  print(json.dumps({key: record[key] for key in ("method", "suite", "seed", "step",
                                                 "selection_score", "success_rate")}))


if __name__ == "__main__":
  common.run(main)
