r"""Phase 2: fine-tune the pre-trained agent on the prior/target mixture (PTR, BC finetune, AR-BC).

  python -m launch.finetune --config=experiments/configs/ptr_sim.py:ptr --workdir=runs/ptr_s0 \
      [--config.seed=1 --config.finetune.tau=0.7 ...]

Continues the latest checkpoint of <workdir>/pretrain (or of config.finetune.init_workdir) with
the very same agent and optimiser state, after checking that pre-training finished and that the
config and task vocabulary are compatible; --config.finetune.init_step=N starts from checkpoint
N instead (of a finished or unfinished pre-training). Writes <workdir>/finetune/: orbax checkpoints (all kept, for checkpoint
selection), metrics.jsonl and TensorBoard events. Re-running the same command resumes from the
latest fine-tuning checkpoint.

Data parallelism over all local devices: --config.mesh.num_devices=0 (or N; batch sizes must be
multiples of the device count). Several hosts: the same command on every host with
--config.mesh.multi_host=True (jax.distributed is started here, before any other jax call).
"""

from launch import common

if __name__ == "__main__":
  common.run_phase("finetune")
