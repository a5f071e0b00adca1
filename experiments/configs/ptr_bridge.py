r"""PTR and its baselines on real BridgeData V2 (paper Tables 1-3: the real-robot scenarios).

Arg: "<method>[,<scenario>][,smoke]", method one of `methods.METHODS` (default ptr), scenario
  pnp_heldout_toykitchen6  (default) pre-train on bridge pick-and-place with every toykitchen6
                           scene held out; fine-tune on the target demos of new tasks there
  door                     pre-train on all of bridge; fine-tune on door-opening demos
Both need the data on disk (RLDS/TFDS, read with TensorFlow: the target in memory, the prior
streamed, see below):

  python -m launch.validate_data --data_dir=/data/tfds --dataset=bridge_dataset
  python -m launch.inspect_data --config=experiments/configs/ptr_bridge.py:ptr \
      --config.data.prior_path=/data/tfds/bridge_dataset \
      --config.data.target_path=/data/tfds/my_toykitchen6_targets
  python -m launch.pretrain --config=experiments/configs/ptr_bridge.py:ptr \
      --config.data.prior_path=/data/tfds/bridge_dataset \
      --config.data.target_path=/data/tfds/my_toykitchen6_targets --workdir=runs/bridge_ptr
  python -m launch.finetune --config=experiments/configs/ptr_bridge.py:ptr \
      --config.data.prior_path=... --config.data.target_path=... --workdir=runs/bridge_ptr

Paths are "<tfds data_dir>/<dataset name>" and placeholders: the config refuses to run without
them. The target demos hold out 20% of their episodes for checkpoint selection unless
data.heldout_path names a separate set. launch.inspect_data prints what the prior, target and
held-out filters select; training refuses a filter that selects nothing and target episodes
that are also prior episodes.

Actions are normalised with the prior dataset's statistics (data.action_normalization =
"dataset": per dimension its 1st..99th percentile maps to [-1, 1], the gripper 0..1): real
BridgeData holds rotation deltas beyond the WidowX's nominal +-0.25 rad. "fixed" uses
data.action_low / data.action_high (default the WidowX bounds) instead. Episodes without an
is_last step (truncated recordings) are kept with their last steps unrewarded and not
terminal; data.prior_filter.drop_truncated=True leaves them out.

Real-robot hyperparameters (the paper, App. D-F): alpha = 10, gamma = 0.96 (30-40-step episodes),
128x128 images, ResNet-34 with GroupNorm and learned spatial embeddings, batch 64, tau = 0.9.
The prior is streamed by the tf.data pipeline (data.stream_prior; holding bridge in memory at
128x128 would take ~2.2M x 48 KiB = 100 GiB); a resumed run reshuffles the prior stream (exact
resumption holds for in-memory data only).
"""

from __future__ import annotations

import ml_collections

from experiments.configs import methods
from ptr_jax.agents import configs as agent_configs

SCENARIOS = ("pnp_heldout_toykitchen6", "door")
ARCHITECTURE = "resnet34"


def _prior_filter(scenario: str) -> dict:
  if scenario == "pnp_heldout_toykitchen6":
    return dict(exclude_scenes=("toykitchen6",), task_pattern="pnp|put|place|pick|take")
  return {}


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  method, variants = methods.parse_arg(arg, variants=("smoke", *SCENARIOS))
  smoke = "smoke" in variants
  scenarios = sorted(variants & set(SCENARIOS))
  if len(scenarios) > 1:
    raise ValueError(f"config arg {arg!r} names several scenarios: {scenarios}")
  scenario = scenarios[0] if scenarios else SCENARIOS[0]

  agent = agent_configs.cql_config(ARCHITECTURE)  # alpha 10, gamma 0.96 are its defaults
  if smoke:
    config = methods.experiment_config(method, cql_agent=methods.make_tiny(agent),
                                       architecture=ARCHITECTURE, **methods.SMOKE_SCHEDULE)
    methods.shrink_bc_policy(config, agent.policy.hidden_dims)
  else:
    config = methods.experiment_config(
        method, cql_agent=agent, architecture=ARCHITECTURE, pretrain_steps=200_000,
        finetune_steps=50_000, batch_size=64, tau=0.9, log_every=500,
        pretrain_checkpoint_every=10_000, finetune_checkpoint_every=2_500)

  config.scenario = scenario
  placeholder = ml_collections.config_dict.placeholder
  config.data = ml_collections.ConfigDict(dict(
      format="rlds",
      prior_path=placeholder(str),
      target_path=placeholder(str),
      heldout_path=placeholder(str),
      heldout_fraction=0.2,
      split_seed=0,
      image_size=32 if smoke else 128,
      stored_image_size=256,  # frame size in the RLDS files (bridge: 256x256 JPEGs)
      placement=placeholder(str),  # device | host; unset: device for in-memory data
      **methods.data_labels(num_placeholders=4),
      action_normalization="dataset",  # real actions exceed the WidowX's nominal bounds
      prior_filter=_prior_filter(scenario),
      target_filter={},
      # Stream the prior with tf.data instead of holding it in memory (~100 GiB at 128x128);
      # the target demos stay in memory. The smoke variant holds both in memory.
      stream_prior=not smoke,
      shuffle_buffer=20_000,  # JPEG-encoded transitions
      num_threads=8,
      ram_budget_gb=16.0,
  ))
  config.log = methods.log_config()
  return config
