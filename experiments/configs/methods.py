"""PTR and its baselines as switches of one trainer (agent kind, policy kind, data schedule).

Each method is a row of the paper's tables; `experiment_config` turns a method name into the
`agent`, `pretrain` and `finetune` sub-dicts that `ptr_jax.train` reads:

  method            agent  policy          phase 1 (pretrain)          phase 2 (finetune)
  ptr               cql    tanh-Gaussian   prior only (tau = 1)        prior/target mix (tau)
  cql_joint (COG)   cql    tanh-Gaussian   mix from step 0 (tau)       -
  cql_target_only   cql    tanh-Gaussian   target only (tau = 0)       -
  cql_zero_shot     cql    tanh-Gaussian   prior only                  -
  bc_finetune       bc     deterministic   prior only                  prior/target mix (tau)
  bc_joint          bc     deterministic   mix from step 0             -
  bc_target_only    bc     deterministic   target only                 -
  bc_zero_shot      bc     deterministic   prior only                  -
  awbc              bc     deterministic   mix from step 0, weighted by a frozen fine-tuned PTR
                                           critic (config.awbc_workdir)
  ar_bc             bc     autoregressive  prior only                  prior/target mix (tau)

Single-phase methods train for pretrain_steps + finetune_steps, the length of a two-phase run.
"""

from __future__ import annotations

import ml_collections

from ptr_jax.agents import configs as agent_configs
from ptr_jax.types import ActionBounds

WIDOWX = ActionBounds()  # the default action bounds: the WidowX 250 of bridge and the simulator

METHODS = ("ptr", "bc_finetune", "bc_joint", "cql_joint", "bc_target_only", "cql_target_only",
           "bc_zero_shot", "cql_zero_shot", "awbc", "ar_bc")
# method -> (agent kind, phase-1 schedule, has a fine-tuning phase)
_SWITCHES = {
    "ptr": ("cql", "prior", True),
    "cql_joint": ("cql", "joint", False),
    "cql_target_only": ("cql", "target", False),
    "cql_zero_shot": ("cql", "prior", False),
    "bc_finetune": ("bc", "prior", True),
    "bc_joint": ("bc", "joint", False),
    "bc_target_only": ("bc", "target", False),
    "bc_zero_shot": ("bc", "prior", False),
    "awbc": ("bc", "joint", False),
    "ar_bc": ("bc", "prior", True),
}


def parse_arg(arg: str | None, *, default_method: str = "ptr",
              variants: tuple[str, ...] = ()) -> tuple[str, set[str]]:
  """"method[,variant...]" -> (method, variants); ValueError naming the options otherwise."""
  tokens = [token.strip() for token in (arg or "").split(",") if token.strip()]
  methods = [token for token in tokens if token in METHODS]
  rest = {token for token in tokens if token not in METHODS}
  unknown = rest - set(variants)
  if len(methods) > 1 or unknown:
    raise ValueError(f"config arg {arg!r}: expected one method of {list(METHODS)} and variants "
                     f"of {list(variants)}")
  return (methods[0] if methods else default_method), rest


def phase(num_steps: int, *, tau: float, batch_size: int, log_every: int,
          checkpoint_every: int, max_to_keep: int) -> ml_collections.ConfigDict:
  return ml_collections.ConfigDict(dict(num_steps=num_steps, batch_size=batch_size, tau=tau,
                                        log_every=log_every, checkpoint_every=checkpoint_every,
                                        max_to_keep=max_to_keep))


def agent_config(method: str, cql_agent: ml_collections.ConfigDict,
                 architecture: str) -> ml_collections.ConfigDict:
  """The agent of `method`: the CQL agent itself, or a BC agent on the same backbone."""
  kind = _SWITCHES[method][0]
  if kind == "cql":
    return cql_agent
  agent = agent_configs.bc_config(architecture)
  agent.encoder = cql_agent.encoder.copy_and_resolve_references()
  agent.augment = cql_agent.augment.copy_and_resolve_references()
  agent.action_dim = cql_agent.action_dim
  if method == "ar_bc":
    agent.policy.kind = "autoregressive"
  if method == "awbc":
    agent.awbc.enabled = True
    agent.awbc.agent = cql_agent.copy_and_resolve_references()  # the frozen PTR networks
  return agent


def experiment_config(method: str, *, cql_agent: ml_collections.ConfigDict, architecture: str,
                      pretrain_steps: int, finetune_steps: int, batch_size: int, tau: float,
                      log_every: int, pretrain_checkpoint_every: int,
                      finetune_checkpoint_every: int) -> ml_collections.ConfigDict:
  """seed, method, agent, pretrain, finetune, selection, mesh (and awbc_workdir) for one
  method."""
  if method not in _SWITCHES:
    raise ValueError(f"unknown method {method!r}; expected one of {list(METHODS)}")
  _, schedule, two_phase = _SWITCHES[method]
  config = ml_collections.ConfigDict()
  config.method = method
  config.seed = 0
  config.agent = agent_config(method, cql_agent, architecture)
  phase1_tau = {"prior": 1.0, "joint": tau, "target": 0.0}[schedule]
  phase1_steps = pretrain_steps if two_phase else pretrain_steps + finetune_steps
  # Single-phase runs are selected from: they keep every checkpoint, as many as fine-tuning
  # saves (spread over the longer run; a ResNet-18 CQL checkpoint is ~340 MiB, and the interval
  # of fine-tuning would keep 3x as many, 30 GB for 3 seeds of the GPU table).
  config.pretrain = phase(
      phase1_steps, tau=phase1_tau, batch_size=batch_size, log_every=log_every,
      checkpoint_every=(pretrain_checkpoint_every if two_phase else
                        finetune_checkpoint_every * phase1_steps // finetune_steps),
      max_to_keep=2 if two_phase else 0)
  config.finetune = phase(finetune_steps, tau=tau, batch_size=batch_size, log_every=log_every,
                          checkpoint_every=finetune_checkpoint_every, max_to_keep=0)
  config.finetune.enabled = two_phase
  # Another run's phase workdir to fine-tune from (default: <workdir>/pretrain).
  config.finetune.init_workdir = ml_collections.config_dict.placeholder(str)
  # The checkpoint step of that run to fine-tune from (default: its latest, which must end it).
  config.finetune.init_step = ml_collections.config_dict.placeholder(int)
  config.awbc_workdir = ml_collections.config_dict.placeholder(str)  # AW-BC: <PTR run>/finetune
  # Checkpoint selection (ptr_jax.selection): CQL runs by their Q curves on the held-out target
  # demos; BC runs by their held-out action MSE (the paper's App. D) or "last".
  config.selection = ml_collections.ConfigDict(dict(bc_metric="heldout_action_mse"))
  config.mesh = mesh_config()
  return config


# The CPU-test scale shared by every experiment family's `smoke` variant.
SMOKE_SCHEDULE = dict(pretrain_steps=16, finetune_steps=16, batch_size=8, tau=0.9, log_every=4,
                      pretrain_checkpoint_every=8, finetune_checkpoint_every=8)


def make_tiny(agent: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """Shrinks a CQL agent config to CPU-test size: 3-layer conv encoder, 32-wide MLPs."""
  agent.encoder.architecture = "small_conv"
  agent.encoder.embed_dim = 16
  agent.critic.hidden_dims = (32, 32)
  agent.policy.hidden_dims = (32, 32)
  return agent


def shrink_bc_policy(config: ml_collections.ConfigDict, hidden_dims) -> None:
  """BC methods build their own policy config: give it the smoke widths and few bins."""
  if config.agent.kind == "bc":
    config.agent.policy.hidden_dims = hidden_dims
    config.agent.policy.num_bins = 11


def mesh_config() -> ml_collections.ConfigDict:
  """Devices for `ptr_jax.parallel.mesh_from_config`: num_devices 1 = the single-device path,
  N > 1 = data parallelism over the first N devices, 0 = all devices (batch sizes must be
  multiples of the device count). multi_host starts jax.distributed in the launcher; an empty
  coordinator_address, num_processes 0 and process_id -1 are detected from the cluster."""
  return ml_collections.ConfigDict(dict(num_devices=1, multi_host=False, coordinator_address="",
                                        num_processes=0, process_id=-1))


def uses_prior_data(method: str) -> bool:
  return _SWITCHES[method][1] != "target"


def data_labels(num_placeholders: int) -> dict:
  """The data config fields every experiment shares: reward labelling (the paper, App. E: the
  last 3 steps of a demo are successes, r' = 11 * r - 1), the action bounds and the target task
  slots."""
  return dict(
      camera="image_0",
      reward_steps=3,
      reward_scale=11.0,
      reward_shift=-1.0,
      # Raw action bounds mapped to [-1, 1] (the WidowX 250's; actions outside are clipped).
      action_low=WIDOWX.low,
      action_high=WIDOWX.high,
      num_placeholders=num_placeholders,  # reserved one-hot slots for the target tasks
      target_aliases={},      # target task -> existing task, to re-target an id instead
  )


def log_config() -> ml_collections.ConfigDict:
  """Trackers: JSONL and TensorBoard always; wandb when a project is named."""
  return ml_collections.ConfigDict(dict(wandb_project="", wandb_name=""))
