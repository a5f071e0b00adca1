r"""Evaluates a run's selected checkpoint in the simulator (success rate with a 95% interval).

  python -m launch.evaluate --config=experiments/configs/ptr_sim.py:ptr --workdir=runs/ptr_s0 \
      [--config.eval.num_episodes=100 --config.eval.backend=mjx]

Uses the checkpoint that launch.select_checkpoint chose (else the last one) of <workdir>/finetune
(else <workdir>/pretrain); writes eval.json and rollout GIFs there and prints the record.
"""

import json

from absl import app, flags
from ml_collections import config_flags

from ptr_jax import evaluation, train

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Experiment config file, e.g. experiments/configs/ptr_sim.py:ptr",
    lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Experiment directory of the run to evaluate.",
                               required=True)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  train.hide_gpus_from_tensorflow()
  record = evaluation.run(_CONFIG.value, _WORKDIR.value)
  print(json.dumps({key: record[key] for key in ("method", "suite", "seed", "step",
                                                 "selection_score", "success_rate")}))


if __name__ == "__main__":
  flags.mark_flags_as_required(["config"])
  app.run(main)
