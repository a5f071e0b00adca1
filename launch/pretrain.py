r"""Phase 1: pre-train from scratch (PTR's multi-task CQL, or any baseline's single phase).

  python -m launch.pretrain --config=experiments/configs/ptr_sim.py:ptr --workdir=runs/ptr_s0 \
      [--config.seed=1 --config.pretrain.num_steps=5000 ...]

Writes <workdir>/pretrain/: orbax checkpoints, metrics.jsonl and TensorBoard events. Re-running
the same command resumes from the latest checkpoint.

Data parallelism over all local devices: --config.mesh.num_devices=0 (or N; batch sizes must be
multiples of the device count). Several hosts: the same command on every host with
--config.mesh.multi_host=True (jax.distributed is started here, before any other jax call).
"""

from launch import common

if __name__ == "__main__":
  common.run_phase("pretrain")
