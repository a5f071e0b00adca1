"""Where an experiment keeps its phases and a results table its method-seeds.

    <workdir>/pretrain, <workdir>/finetune        phase_workdir(workdir, phase)
    <table workdir>/<method>/seed_<seed>          seed_workdir(table_workdir, method, seed)

Selection and evaluation read the last phase an experiment trained (`last_phase_workdir`).
"""

from __future__ import annotations

import os

from ptr_jax import checkpoints


def phase_workdir(workdir: str, phase: str) -> str:
  """An experiment's workdir holds one subdirectory per phase: <workdir>/<phase>."""
  return os.path.join(workdir, phase)


def last_phase_workdir(workdir: str) -> str:
  """The phase that selection and evaluation read: <workdir>/finetune when it holds
  checkpoints, else <workdir>/pretrain (single-phase methods)."""
  finetune = phase_workdir(workdir, "finetune")
  return finetune if checkpoints.all_steps(finetune) else phase_workdir(workdir, "pretrain")


def seed_workdir(workdir: str, method: str, seed: int) -> str:
  """<workdir>/<method>/seed_<seed>: one method-seed's experiment workdir in a results table."""
  return os.path.join(workdir, method, f"seed_{seed}")
