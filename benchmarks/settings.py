"""The learner settings the throughput benchmarks time (`update_step`, `profile`, `train_loop`):
one CQL agent config and batch shape per name, and the jitted step, state and batch of each."""

from __future__ import annotations

import functools

import jax
import numpy as np

from benchmarks.common import apply_overrides, random_batch
from ptr_jax import dispatch
from ptr_jax.agents import common, configs, cql

# name: (architecture, image size, batch, share_encoder, compute dtype)
SETTINGS = {
    "paper_shared_fp32": ("resnet34", 128, 64, True, "float32"),
    "paper_independent_fp32": ("resnet34", 128, 64, False, "float32"),
    "paper_shared_bf16": ("resnet34", 128, 64, True, "bfloat16"),
    "paper_independent_bf16": ("resnet34", 128, 64, False, "bfloat16"),
    "b256_shared_bf16": ("resnet34", 128, 256, True, "bfloat16"),
    "b256_independent_bf16": ("resnet34", 128, 256, False, "bfloat16"),
    "b512_independent_bf16": ("resnet34", 128, 512, False, "bfloat16"),
    # experiments/configs/ptr_sim.py: independent encoders (vmapped: grouped convolutions) vs one,
    # on the 64x64 frames the table trained on before its move to 128x128 (`sim128_*`)
    "sim_resnet18_fp32": ("resnet18", 64, 64, False, "float32"),
    "sim_resnet18_shared_fp32": ("resnet18", 64, 64, True, "float32"),
    "sim_resnet18_shared_bf16": ("resnet18", 64, 64, True, "bfloat16"),
    "sim128_resnet18_shared_fp32": ("resnet18", 128, 64, True, "float32"),
    "sim128_resnet18_shared_bf16": ("resnet18", 128, 64, True, "bfloat16"),
    "tiny": ("small_conv", 32, 8, False, "float32"),
}
GROUPS = {"paper": [k for k in SETTINGS if k.startswith(("paper", "b256", "b512"))],
          "tiny": ["tiny"]}


def agent_config(name: str, overrides=()):
  """The CQL agent config of one setting, with KEY=VALUE overrides."""
  architecture, _, _, share_encoder, dtype = SETTINGS[name]
  config = configs.cql_config(architecture)
  config.critic.share_encoder = share_encoder
  config.compute_dtype = dtype
  apply_overrides(config, overrides)
  return config


def build(name: str, overrides=(), seeds: int = 1, seed_batching: str = "vmap"):
  """(jitted donating step, state, batch, config) for one setting; seeds > 1 stacks that many
  independent agents and batches and runs the update over them as `train.train_seeds` does
  (`dispatch.over_seeds`: seed_batching "vmap" or "unroll")."""
  _, image_size, batch_size, _, _ = SETTINGS[name]
  config = agent_config(name, overrides)
  update = functools.partial(cql.update, config=config)
  batches = [random_batch(np.random.default_rng(seed), batch_size, image_size)
             for seed in range(seeds)]
  states = [cql.create(config, jax.random.key(seed), batches[0]) for seed in range(seeds)]
  if seeds == 1:
    return jax.jit(update, donate_argnums=0), states[0], jax.device_put(batches[0]), config
  return (jax.jit(dispatch.over_seeds(update, seeds, seed_batching), donate_argnums=0),
          common.stack_trees(states),
          jax.device_put(common.stack_trees(batches, np)), config)
