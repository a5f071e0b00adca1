"""What every agent shares: the `AgentState` pytree, network builders, one optimiser per params
subtree, Polyak averaging and a Flax apply helper that threads BatchNorm statistics."""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from ptr_jax import networks

PyTree = Any


@flax.struct.dataclass
class AgentState:
  """Everything an agent's update reads and writes.

  params: subtree name -> params ("critic", "policy", "temperature", "lagrange"), one optimiser
    per subtree in `opt_states` (same keys).
  batch_stats: subtree name -> BatchNorm statistics; empty dicts unless norm == "batch".
  target_params / target_batch_stats: Polyak-averaged copies ("critic" only; empty for BC).
  frozen: read-only variables of another agent (the PTR critic and policy whose Q-values weight
    advantage-weighted BC); empty otherwise.
  rng: the key that `update` splits at its top; step: number of updates applied.
  """

  step: jax.Array
  rng: jax.Array
  params: dict[str, PyTree]
  batch_stats: dict[str, PyTree]
  opt_states: dict[str, PyTree]
  target_params: dict[str, PyTree]
  target_batch_stats: dict[str, PyTree]
  frozen: dict[str, PyTree]


def compute_dtype(config):
  dtypes = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
  if config.compute_dtype not in dtypes:
    raise ValueError(f"compute_dtype must be one of {sorted(dtypes)}, got {config.compute_dtype!r}")
  return dtypes[config.compute_dtype]


def _encoder_kwargs(config, train: bool) -> flax.core.FrozenDict:
  return flax.core.FrozenDict(networks.encoder_kwargs(config.encoder), train=train,
                              dtype=compute_dtype(config))


def make_critic(config, *, train: bool) -> networks.CriticEnsemble:
  c = config.critic
  head = flax.core.FrozenDict(hidden_dims=tuple(c.hidden_dims),
                              action_every_layer=c.action_every_layer,
                              embedding_every_layer=c.embedding_every_layer,
                              dtype=compute_dtype(config))
  return networks.CriticEnsemble(encoder=_encoder_kwargs(config, train), head=head, num_qs=c.num_qs,
                                 share_encoder=c.share_encoder)


def make_policy(config, action_dim: int, *, train: bool) -> nn.Module:
  p = config.policy
  common = dict(encoder=_encoder_kwargs(config, train), action_dim=action_dim,
                hidden_dims=tuple(p.hidden_dims), use_states=p.use_states,
                dtype=compute_dtype(config))
  if p.kind == "gaussian":
    return networks.GaussianPolicy(log_std_min=p.log_std_min, log_std_max=p.log_std_max, **common)
  if p.kind == "deterministic":
    return networks.DeterministicPolicy(dropout_rate=p.dropout_rate, train=train, **common)
  if p.kind == "autoregressive":
    return networks.AutoregressivePolicy(num_bins=p.num_bins, dropout_rate=p.dropout_rate,
                                         train=train, **common)
  raise ValueError(f"unknown policy kind {p.kind!r}; expected gaussian|deterministic|autoregressive")


def critic_states(config, batch_states):
  """The proprio input of the critic: the states, or None when the critic ignores them."""
  return batch_states if config.critic.use_states else None


def adam(learning_rate: float, grad_clip: float) -> optax.GradientTransformation:
  if grad_clip > 0:
    return optax.chain(optax.clip_by_global_norm(grad_clip), optax.adam(learning_rate))
  return optax.adam(learning_rate)


@functools.partial(jax.jit, static_argnums=0, static_argnames="method")
def init_variables(module: nn.Module, rngs, *args, method: Callable | None = None):
  """module.init (of `method`, default __call__) under jit, compiled once per module
  configuration (modules are hashable config). Against running it eagerly this saved little:
  6.4 s against 8.7 s for the first tiny CQL agent on 2 CPU cores, 2026-12-20; later ones take
  0.1 s either way."""
  return module.init(rngs, *args, method=method)


def split_variables(variables) -> tuple[PyTree, PyTree]:
  """Flax variables -> (params, batch_stats or {})."""
  variables = flax.core.unfreeze(variables)
  return variables["params"], variables.get("batch_stats", {})


def apply(module: nn.Module, params, batch_stats, *args, method: Callable | None = None,
          rngs=None, update_stats: bool = False):
  """module.apply with BatchNorm statistics threaded through.

  Returns (output, batch_stats): the statistics after this call when `update_stats`, else the
  ones passed in (a BatchNorm module in training mode always computes new ones; only the passes
  that should move them keep them).
  """
  if not batch_stats:
    return module.apply({"params": params}, *args, method=method, rngs=rngs), batch_stats
  out, updates = module.apply({"params": params, "batch_stats": batch_stats}, *args,
                              method=method, rngs=rngs, mutable=["batch_stats"])
  return out, (updates["batch_stats"] if update_stats else batch_stats)


def apply_gradients(txs: dict[str, optax.GradientTransformation], params, opt_states, grads):
  """One optimiser step per subtree; returns (params, opt_states, grad norms per subtree)."""
  new_params, new_opt_states, grad_norms = dict(params), dict(opt_states), {}
  for name, tx in txs.items():
    updates, new_opt_states[name] = tx.update(grads[name], opt_states[name], params[name])
    new_params[name] = optax.apply_updates(params[name], updates)
    grad_norms[name] = optax.global_norm(grads[name])
  return new_params, new_opt_states, grad_norms


def polyak(target, online, rate: float):
  """target <- rate * online + (1 - rate) * target."""
  return jax.tree.map(lambda t, o: (1.0 - rate) * t + rate * o, target, online)


def stack_trees(trees, xp=jnp):
  """Same-structure pytrees (agent states, batches) -> one pytree with a leading axis, for an
  update vmapped over seeds; xp=np stacks host arrays without touching the device."""
  return jax.tree.map(lambda *leaves: xp.stack(leaves), *trees)


def tile_rows(x, times: int, *, ensemble_axis: bool = False):
  """Repeats rows sample-major: (M, D) -> (times*M, D), row s*M + m = x[m]; with
  `ensemble_axis`, (Q, M, D) -> (Q, times*M, D). Used on embeddings, never on images."""
  return jnp.tile(x, (1, times, 1) if ensemble_axis else (times, 1))


def check_action_dim(config, actions) -> int:
  if actions.shape[-1] != config.action_dim:
    raise ValueError(f"config.action_dim is {config.action_dim} but the batch has "
                     f"{actions.shape[-1]}-D actions")
  return config.action_dim


class Example(NamedTuple):
  """The few rows of a batch used to initialise parameters."""

  images: jax.Array
  states: jax.Array
  tasks: jax.Array
  actions: jax.Array


def example_rows(batch, rows: int = 2) -> Example:
  images = jnp.asarray(batch.images[:rows], jnp.float32) / 255.0
  return Example(images, jnp.asarray(batch.states[:rows]), jnp.asarray(batch.tasks[:rows]),
                 jnp.asarray(batch.actions[:rows]))
