"""Default agent configs. Experiment configs under `experiments/configs/` start from these.

Every algorithmic choice of the paper (Sections 4.1-4.2, Appendices D-F) is a field here; the
paper's value is the default, and the authors' code facts are noted where they differ.
"""

from __future__ import annotations

import copy
from typing import Mapping

import ml_collections

# Learner options since removed (not in PTR, no config used them, and they did not help the
# simulated table), at their off values: checkpoints written before the removal store them so,
# and the code that remains computes what the code that wrote them computed.
REMOVED_OPTIONS = {"cql.uniform_gripper_samples": False, "cql.gripper_choice_weight": 0.0,
                   "cql.actor_on_critic_embedding": False}


def encoder_config(architecture: str = "resnet34") -> ml_collections.ConfigDict:
  return ml_collections.ConfigDict(dict(
      architecture=architecture,  # resnet18 | resnet34 | resnet50 | small_conv | impala
      norm="group",               # group | batch | layer | none
      num_groups=4,
      num_filters=64,
      stage_strides=(2, 1, 1, 1),  # authors' layout: 128x128 -> 16x16 feature map
      pooling="spatial_learned",  # spatial_learned | spatial_softmax | avg
      num_spatial_features=0,     # K; 0 = 8 for ResNet-18/34, 4 for ResNet-50
      embed_dim=256,
  ))


def _common(architecture: str) -> ml_collections.ConfigDict:
  return ml_collections.ConfigDict(dict(
      encoder=encoder_config(architecture),
      policy=dict(
          kind="gaussian",        # gaussian | deterministic | autoregressive
          hidden_dims=(256, 256, 256),
          log_std_min=-5.0,
          log_std_max=2.0,
          dropout_rate=0.0,
          num_bins=100,           # autoregressive only
          use_states=True,
      ),
      augment=dict(
          enabled=True,
          crop_padding=4,
          brightness=0.2,
          contrast=0.1,
          saturation=0.1,
          hue=0.03,
          jitter_probability=0.8,
      ),
      action_dim=7,               # bridge: delta xyz, delta rpy, gripper
      compute_dtype="float32",    # float32 | bfloat16 (params stay float32)
  ))


def cql_config(architecture: str = "resnet34") -> ml_collections.ConfigDict:
  """Multi-task CQL(H) as in PTR (real-robot values: alpha 10, gamma 0.96)."""
  config = _common(architecture)
  config.kind = "cql"
  config.critic = dict(
      hidden_dims=(256, 256, 256),
      action_every_layer=True,
      embedding_every_layer=False,  # the authors' code re-concatenates the embedding too
      use_states=False,
      num_qs=2,
      share_encoder=False,          # the authors' layout shares one encoder between the heads
  )
  config.optim = dict(critic_lr=3e-4, policy_lr=1e-4, temperature_lr=3e-4, lagrange_lr=3e-4,
                      grad_clip=0.0)  # grad_clip 0 = off
  config.discount = 0.96
  config.target_update_rate = 0.005  # Polyak
  config.init_temperature = 1.0
  config.target_entropy = 0.0        # 0 = -|A|
  config.cql = dict(
      alpha=10.0,
      lagrange=False,                # tune alpha to keep the CQL gap at target_action_gap
      target_action_gap=1.0,
      num_sampled_actions=4,         # policy samples at s and uniform samples, each
      sample_next_actions=False,     # also policy samples at s' [reference CQL]
      importance_sampling=True,      # subtract log-densities in the logsumexp (CQL(H) with IS)
      temperature=1.0,               # logsumexp temperature
      backup="max",                  # max | mean | entropy
      num_backup_actions=4,          # actions sampled at s' for the max backup
      target_q_range=(),             # (lo, hi): clip the Bellman target to the returns the
                                     # rewards allow (not in PTR: () = off, the default)
      actor_bc_weight=0.0,           # > 0 adds weight * ||tanh(mean) - a_data||^2 to the actor
                                     # loss (TD3+BC-style; not in PTR: off by default)
  )
  return config


def bc_config(architecture: str = "resnet34") -> ml_collections.ConfigDict:
  """BC baselines: deterministic MSE with dropout 0.4 (default), autoregressive BC, and
  advantage-weighted BC (awbc.enabled) whose weights come from a frozen PTR critic."""
  config = _common(architecture)
  config.kind = "bc"
  config.policy.kind = "deterministic"
  config.policy.dropout_rate = 0.4
  config.optim = dict(policy_lr=1e-4, grad_clip=0.0)
  config.awbc = dict(
      enabled=False,
      num_sampled_actions=4,  # max over the data action and these samples of the frozen policy
      beta=1.0,               # weights exp((Q(s,a) - max_a' Q(s,a')) / beta)
      max_weight=1.0,
      agent=cql_config(architecture),  # the frozen PTR agent's config (its networks)
  )
  return config


def without_removed_options(stored: Mapping) -> dict:
  """A stored agent config (JSON) without the REMOVED_OPTIONS, also in an AW-BC config's frozen
  PTR agent, so that a checkpoint from before their removal resumes and fine-tunes. ValueError
  for one that was on: the code that trained that checkpoint is gone."""
  stored = copy.deepcopy(dict(stored))
  for agent in (stored, stored.get("awbc", {}).get("agent", {})):
    for name, off in REMOVED_OPTIONS.items():
      group, field = name.split(".")
      value = agent.get(group, {}).pop(field, off)
      if value != off:
        raise ValueError(f"the checkpoint was trained with {name}={value!r}, an option this "
                         "version of the learner no longer has")
  return stored


def get_config(kind: str = "cql", architecture: str = "resnet34") -> ml_collections.ConfigDict:
  if kind == "cql":
    return cql_config(architecture)
  if kind == "bc":
    return bc_config(architecture)
  raise ValueError(f"unknown agent kind {kind!r}; expected 'cql' or 'bc'")
