r"""PTR and its baselines on the simulated WidowX suites (paper Table 7: simulated bin-sort).

Arg: "<method>[,<suite>][,smoke]" for one method, or "table[,<suite>][,smoke]" for the whole
table (every method x `seeds`, for launch.reproduce). method: one of `methods.METHODS` (default
ptr); suite (`envs.suites`, scene version 4): bin_sort (default: the paper's two-object sort
from 5 target demos), bin_sort_100 (100 target demos instead of 5), pick_place and
pick_place_10 (a single pick-and-place from 100 or 10 demos in the held-out domain, the scene's
learnability check). BC's calibration (docs/simulator.md, "Calibration") holds for bin_sort and
pick_place; pick_place_10 stays above its 10-50% (57%).

Data (TF-free npz files; the held-out target demos for checkpoint selection use another seed):

  python -m launch.generate_data --suite=bin_sort --size=full --out_dir=runs/sim_data
  python -m launch.generate_data --suite=bin_sort --size=full --datasets=target --seed=1 \
      --out_dir=runs/sim_data/heldout

One method-seed:

  python -m launch.pretrain --config=experiments/configs/ptr_sim.py:ptr --workdir=runs/ptr_s0
  python -m launch.finetune --config=experiments/configs/ptr_sim.py:ptr --workdir=runs/ptr_s0
  python -m launch.select_checkpoint --config=experiments/configs/ptr_sim.py:ptr \
      --workdir=runs/ptr_s0
  python -m launch.evaluate --config=experiments/configs/ptr_sim.py:ptr --workdir=runs/ptr_s0

with overrides such as --config.seed=1 or --config.finetune.tau=0.7. AW-BC needs a fine-tuned
PTR run: --config=...:awbc --config.awbc_workdir=runs/ptr_s0/finetune. The whole table:

  python -m launch.reproduce --config=experiments/configs/ptr_sim.py:table --workdir=runs/table
      [--config.seeds="(0,1,2)" --config.methods=ptr,bc_finetune --config.data_dir=... \
       --config.num_episodes=100 --config.pretrain_steps=12000 --config.finetune_steps=6000 \
       --config.runs.ptr.finetune.tau=0.8]

The `smoke` variant (generate with --size=smoke) is a CPU-sized run: tiny networks, 16 steps per
phase, batch 8, a few evaluation episodes. `quickstart` (what `make quickstart` runs through
launch.quickstart: "table,quickstart") uses the smoke data with small networks and a few hundred
steps.

Simulation hyperparameters (DESIGN section 2): alpha = 1, gamma = 0.98 (60-80-step episodes),
128x128 images at the table's scale (`IMAGE_SIZE`, the data's default rendering: image BC
from 100 pick-and-place demos 90% there against 71-75% at 64x64, docs/simulator.md; the smoke
and quickstart scales train on 64x64, downsampled when loaded), batch 64, tau = 0.9, rewards
11 * r - 1 on the last 3 steps.
"""

from __future__ import annotations

import ml_collections

from experiments.configs import methods
from ptr_jax.agents import configs as agent_configs

# suite -> (prior dataset, target dataset), as `envs.suites` names them (scene version 4): one
# prior serves every suite.
PRIOR_DATASET = "ptr_sim_v4_prior_apart"
SUITE_DATASETS = {suite: (PRIOR_DATASET, f"ptr_sim_v4_{suite}_target")
                  for suite in ("bin_sort", "bin_sort_100", "pick_place", "pick_place_10")}
TARGET_TASKS_PER_SUITE = {}   # suite -> its number of target tasks, where more than one
ARCHITECTURE = "resnet18"
IMAGE_SIZE = 128        # the table's frames: envs.scene.DEFAULT_IMAGE_SIZE, what data is rendered at
SMOKE_IMAGE_SIZE = 64   # the smoke and quickstart scales'
# Paper Table 7 (simulated bin-sort): success rate in %, 95% interval half-width.
PAPER_BIN_SORT = {"bc_joint": (7.00, 0.00), "cql_joint": (8.00, 1.00),
                  "bc_finetune": (4.88, 4.07), "ptr": (17.41, 1.77)}


def cql_agent(smoke: bool) -> ml_collections.ConfigDict:
  agent = agent_configs.cql_config(ARCHITECTURE)
  agent.cql.alpha = 1.0
  agent.discount = 0.98
  # The authors' layout (one encoder, two Q heads): a third fewer FLOPs per CQL step than two
  # encoders (0.63 vs 0.94 TFLOP at 64x64, batch 64), which buys the GPU table more steps.
  agent.critic.share_encoder = True
  return methods.make_tiny(agent) if smoke else agent


# Full scale. The CQL update of 3 seeds trained together at 128x128 (seed_batching unroll)
# runs at 30.5 steps/s in bf16 on an H200 (one seed: 88.3 bf16, 56.9 fp32; BENCHMARKS.md), so
# one method's 12,000 + 6,000 steps take ~10 minutes of the card in bf16 and more in fp32, the
# table's: several 10-minute calls, which benchmarks/device/table.sh resumes.
FULL_PRETRAIN_STEPS = 12_000
FULL_FINETUNE_STEPS = 6_000
FINETUNE_CHECKPOINTS = 10  # fine-tuning checkpoints scored for selection (full scale)


# Each scale's phase lengths and, as divisors of them, its checkpoint cadence: (pretrain steps,
# finetune steps, pretrain checkpoints, finetune checkpoints). A table's --config.pretrain_steps /
# finetune_steps replace the first two at any scale; the cadence follows them.
SCHEDULES = {"full": (FULL_PRETRAIN_STEPS, FULL_FINETUNE_STEPS, 4, FINETUNE_CHECKPOINTS),
             "quickstart": (300, 200, 1, 4),
             "smoke": (methods.SMOKE_SCHEDULE["pretrain_steps"],
                       methods.SMOKE_SCHEDULE["finetune_steps"], 2, 2)}


def _scale(smoke: bool, quickstart: bool) -> str:
  return "quickstart" if quickstart else "smoke" if smoke else "full"


def method_config(method: str, suite: str, smoke: bool, data_dir="runs/sim_data",
                  num_episodes=None, quickstart: bool = False, pretrain_steps=None,
                  finetune_steps=None) -> ml_collections.ConfigDict:
  """One method's experiment config. data_dir / num_episodes / pretrain_steps / finetune_steps
  may be FieldReferences that a table config shares between its methods (None: the scale's
  SCHEDULES entry; the checkpoint cadence is the scale's share of the step counts, and
  single-phase methods train for their sum). quickstart: smoke-sized data, small networks and a
  few hundred steps (the `make quickstart` scale: minutes on 2 CPU cores)."""
  agent = cql_agent(smoke)
  default_pretrain, default_finetune, pretrain_checkpoints, finetune_checkpoints = SCHEDULES[
      _scale(smoke, quickstart)]
  pretrain_steps = default_pretrain if pretrain_steps is None else pretrain_steps
  finetune_steps = default_finetune if finetune_steps is None else finetune_steps
  schedule = dict(pretrain_steps=pretrain_steps, finetune_steps=finetune_steps,
                  pretrain_checkpoint_every=pretrain_steps // pretrain_checkpoints,
                  finetune_checkpoint_every=finetune_steps // finetune_checkpoints)
  if quickstart:
    agent.encoder.embed_dim = 64
    agent.critic.hidden_dims = (128, 128)
    agent.policy.hidden_dims = (128, 128)
    config = methods.experiment_config(method, cql_agent=agent, architecture=ARCHITECTURE,
                                       batch_size=32, tau=0.9, log_every=50, **schedule)
  elif smoke:
    config = methods.experiment_config(
        method, cql_agent=agent, architecture=ARCHITECTURE,
        **{**methods.SMOKE_SCHEDULE, **schedule})
  else:
    config = methods.experiment_config(method, cql_agent=agent, architecture=ARCHITECTURE,
                                       batch_size=64, tau=0.9, log_every=200, **schedule)
    # Seeds trained together (--config.vmap_seeds=True) run written out one after another in
    # the jitted step: at 128x128 the vmapped seeds' grouped convolutions run 2.4x slower
    # (a 3-seed CQL update, bf16, one H200: 30.5 against 12.5 steps/s; BENCHMARKS.md).
    config.pretrain.seed_batching = config.finetune.seed_batching = "unroll"
  if smoke:
    methods.shrink_bc_policy(config, agent.policy.hidden_dims)

  config.suite = suite
  prior_name, target_name = SUITE_DATASETS[suite]
  suffix = "_smoke" if smoke else ""
  config.data = ml_collections.ConfigDict(dict(
      format="npz",
      prior_path=ml_collections.config_dict.placeholder(str),  # unset for target-only methods
      target_path=data_dir + f"/{target_name}{suffix}.npz",
      heldout_path=data_dir + f"/heldout/{target_name}{suffix}.npz",
      heldout_fraction=0.0,   # held-out share of the target demos; used only without heldout_path
      split_seed=0,
      image_size=SMOKE_IMAGE_SIZE if smoke else IMAGE_SIZE,
      placement=ml_collections.config_dict.placeholder(str),  # device | host; unset: device
      **methods.data_labels(num_placeholders=TARGET_TASKS_PER_SUITE.get(suite, 1)),
  ))
  if methods.uses_prior_data(method):
    config.data.prior_path = data_dir + f"/{prior_name}{suffix}.npz"
  num_episodes = num_episodes if num_episodes is not None else (4 if smoke else 100)
  config.eval = ml_collections.ConfigDict(dict(
      tasks=(),               # () = the suite's target tasks
      num_episodes=num_episodes,
      # Environments run at once: all episodes of a task in one batch, so the policy is called
      # once per control step (on a GPU shared by several table processes each call waits behind
      # the others' kernels, so fewer, larger calls finish sooner). 0 = the back end's default.
      batch_size=num_episodes,
      seed=0,                 # initial states come from a stream no demonstration uses
      backend="mujoco",       # mujoco (CPU reference) | mjx (batched on the accelerator)
      num_videos=1 if smoke else 4,
      max_steps=0,            # 0 = the suite's limit (100 for bin-sort, 40 for pick-and-place)
      every_checkpoint=False,  # also evaluate every scored checkpoint: selection vs success
  ))
  config.log = methods.log_config()
  return config


def table_config(suite: str, smoke: bool, quickstart: bool = False) -> ml_collections.ConfigDict:
  """Every method of the table as `runs.<method>`, sharing data_dir and num_episodes.
  quickstart: PTR and BC finetune at the `make quickstart` scale (smoke-sized data)."""
  smoke = smoke or quickstart
  table = ml_collections.ConfigDict()
  table.suite = suite
  table.methods = ("ptr", "bc_finetune") if quickstart else ()  # () = every method
  table.seeds = (0,) if smoke else (0, 1, 2)
  # Train each method's seeds together in one jitted update (on a GPU, one seed's small step
  # leaves the card idle; the runs' seed_batching says how); the numbers equal separate runs
  # to float rounding.
  table.vmap_seeds = False
  table.data_dir = ml_collections.FieldReference("runs/sim_data")
  table.num_episodes = ml_collections.FieldReference(
      20 if quickstart else 4 if smoke else 100)
  # Every method's phase lengths at this scale (single-phase methods train for the sum).
  default_pretrain, default_finetune, _, _ = SCHEDULES[_scale(smoke, quickstart)]
  table.pretrain_steps = ml_collections.FieldReference(default_pretrain)
  table.finetune_steps = ml_collections.FieldReference(default_finetune)
  table.runs = ml_collections.ConfigDict({
      method: method_config(method, suite, smoke, table.get_ref("data_dir"),
                            table.get_ref("num_episodes"), quickstart=quickstart,
                            pretrain_steps=table.get_ref("pretrain_steps"),
                            finetune_steps=table.get_ref("finetune_steps"))
      for method in methods.METHODS})
  table.paper = PAPER_BIN_SORT if suite == "bin_sort" else {}
  # The report's scale: the steps its runs recorded against a full-scale method-seed's, then this.
  table.full_steps = FULL_PRETRAIN_STEPS + FULL_FINETUNE_STEPS
  table.setting = ("quickstart: 2 CPU cores, smoke-sized data, small networks; the GPU-scale "
                   "results and their status are in the README" if quickstart
                   else "smoke: CPU, tiny networks" if smoke else "")
  return table


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  tokens = [token.strip() for token in (arg or "").split(",") if token.strip()]
  is_table = "table" in tokens
  method, variants = methods.parse_arg(",".join(t for t in tokens if t != "table"),
                                       variants=("smoke", "quickstart", *SUITE_DATASETS))
  suites = sorted(variants & set(SUITE_DATASETS))
  if len(suites) > 1:
    raise ValueError(f"config arg {arg!r} names several suites: {suites}")
  suite, smoke = (suites[0] if suites else "bin_sort"), "smoke" in variants
  if is_table:
    return table_config(suite, smoke, quickstart="quickstart" in variants)
  # data_dir is a field of its own, so `--config.data_dir=DIR` moves every dataset path.
  data_dir = ml_collections.FieldReference("runs/sim_data")
  config = method_config(method, suite, smoke or "quickstart" in variants, data_dir,
                         quickstart="quickstart" in variants)
  config.data_dir = data_dir
  return config
