r"""Phase 2: fine-tune the pre-trained agent on the prior/target mixture (PTR, BC finetune, AR-BC).

  python -m launch.finetune --config=experiments/configs/ptr_sim.py:ptr --workdir=runs/ptr_s0 \
      [--config.seed=1 --config.finetune.tau=0.7 ...]

Continues the latest checkpoint of <workdir>/pretrain (or of config.finetune.init_workdir) with
the very same agent and optimiser state, after checking that the config and task vocabulary
are compatible. Writes <workdir>/finetune/: orbax checkpoints (all kept, for checkpoint
selection), metrics.jsonl and TensorBoard events. Re-running the same command resumes from the
latest fine-tuning checkpoint.

Data parallelism over all local devices: --config.mesh.num_devices=0 (or N; batch sizes must be
multiples of the device count). Several hosts: the same command on every host with
--config.mesh.multi_host=True (jax.distributed is started here, before any other jax call).
"""

import json

from absl import app, flags
from ml_collections import config_flags

from ptr_jax import parallel, train

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Experiment config file, e.g. experiments/configs/ptr_sim.py:ptr",
    lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Experiment directory (one per method and seed).",
                               required=True)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  config = _CONFIG.value
  if "mesh" in config:  # before any other jax call
    parallel.initialize_distributed(config.mesh)
  train.hide_gpus_from_tensorflow()
  result = train.run(config, _WORKDIR.value, "finetune")
  print(json.dumps({"phase": "finetune", "step": result.step, "workdir": result.workdir}))


if __name__ == "__main__":
  flags.mark_flags_as_required(["config"])
  app.run(main)
