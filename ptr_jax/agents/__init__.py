"""Agents as pure functions: `create`, `update(state, batch) -> (state, metrics)`, `sample_actions`.

`get_agent(config.kind)` returns the module (`cql` for PTR and CQL baselines, `bc` for the BC
family); both share `AgentState`.
"""

from types import ModuleType

from ptr_jax.agents import bc, cql
from ptr_jax.agents.common import AgentState
from ptr_jax.agents.configs import bc_config, cql_config, get_config


def get_agent(kind: str) -> ModuleType:
  agents = {"cql": cql, "bc": bc}
  if kind not in agents:
    raise ValueError(f"unknown agent kind {kind!r}; expected one of {sorted(agents)}")
  return agents[kind]
