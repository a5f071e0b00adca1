"""Shared fixtures: tiny agent configs and batches for CPU-jit tests."""

import functools
import os
import pathlib

# XLA's CPU compiles dominate this suite (tiny networks, short runs): LLVM optimisation level 0
# cuts them by about a third and the whole suite from 12 to 8 minutes on 2 cores (2026-12-19).
# Set before jax starts a backend; the subprocess tests inherit it.
_xla_flags = os.environ.get("XLA_FLAGS", "")
if "xla_backend_optimization_level" not in _xla_flags:
  os.environ["XLA_FLAGS"] = f"{_xla_flags} --xla_backend_optimization_level=0".strip()

import jax

import numpy as np
import pytest

from ptr_jax.agents import configs
from ptr_jax.types import Batch

IMAGE_SIZE = 16
NUM_TASKS = 3


def pytest_configure(config):
  """In an xdist worker: XLA's executables go to a persistent compilation cache of this run
  (beside the workers' base temporary folders, removed with them), so that a program both
  workers build (the tiny agent's update, a training dispatch) compiles once. Set in the
  worker's jax config, not in the environment: the subprocess tests (the 4-device and 2-host
  workers, which count their compilations) compile on their own."""
  if hasattr(config, "workerinput") and config.option.basetemp:
    cache = pathlib.Path(config.option.basetemp).parent / "xla_compilation_cache"
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def tiny_encoder(config, architecture: str = "small_conv"):
  config.encoder.architecture = architecture
  config.encoder.num_filters = 4
  config.encoder.embed_dim = 16
  return config


def tiny_cql_config(**overrides):
  config = tiny_encoder(configs.cql_config())
  config.critic.hidden_dims = (32, 32)
  config.policy.hidden_dims = (32, 32)
  for key, value in overrides.items():
    target = config
    *path, leaf = key.split(".")
    for part in path:
      target = target[part]
    target[leaf] = value
  return config


def tiny_bc_config(kind: str = "deterministic"):
  config = tiny_encoder(configs.bc_config())
  config.policy.kind = kind
  config.policy.hidden_dims = (32, 32)
  config.policy.num_bins = 11
  config.awbc.agent = tiny_cql_config()
  return config


def heldout_action_mse(agent, state, trajectories, config) -> float:
  """The held-out action MSE computed directly (the reference for ptr_jax.selection's): the
  policy's deterministic actions against the data's, per trajectory, then the mean."""
  return float(np.mean([np.mean((np.asarray(agent.sample_actions(
      state, t.images, t.states, t.tasks, config=config)) - t.actions) ** 2)
                        for t in trajectories]))


def random_batch(seed: int = 0, batch_size: int = 8, image_size: int = IMAGE_SIZE,
                 num_tasks: int = NUM_TASKS) -> Batch:
  rng = np.random.default_rng(seed)
  shape = (batch_size, image_size, image_size, 3)
  return Batch(
      images=rng.integers(0, 256, shape, dtype=np.uint8),
      states=rng.normal(size=(batch_size, 7)).astype(np.float32),
      actions=rng.uniform(-1, 1, (batch_size, 7)).astype(np.float32),
      rewards=rng.choice([-1.0, 10.0], batch_size).astype(np.float32),
      masks=rng.choice([0.0, 1.0], batch_size, p=[0.2, 0.8]).astype(np.float32),
      next_images=rng.integers(0, 256, shape, dtype=np.uint8),
      next_states=rng.normal(size=(batch_size, 7)).astype(np.float32),
      tasks=np.eye(num_tasks, dtype=np.float32)[rng.integers(0, num_tasks, batch_size)])


_COMPILED = {}


def jitted_update(agent, config, donate: bool = False, long_run: bool = False):
  """jax.jit(agent.update) for `config`, compiled once per test session and config.

  long_run: for tests that take hundreds of steps. Their update is compiled at XLA's
  optimisation level 2, which compiles about as fast as level 0 (the suite's, above) and runs
  2.5x faster (tiny CQL step, 2 cores, 2026-12-19: 13.6 s compile and 39 ms/step against 12.8 s
  and 100 ms/step).
  """
  key = (agent.__name__, config.to_json_best_effort(), donate, long_run)
  if key not in _COMPILED:
    _COMPILED[key] = jax.jit(
        functools.partial(agent.update, config=config), donate_argnums=0 if donate else (),
        compiler_options={"xla_backend_optimization_level": 2} if long_run else None)
  return _COMPILED[key]


def truncate_arrays(checkpoint: str) -> None:
  """Cuts every array file of a checkpoint's state in half, as a crashed disk or copy would."""
  for root, _, names in os.walk(os.path.join(checkpoint, "state")):
    if os.path.basename(root) == "d":  # OCDBT's data files
      for name in names:
        path = os.path.join(root, name)
        os.truncate(path, os.path.getsize(path) // 2)


@pytest.fixture(scope="session")
def batch():
  return random_batch()


# Seconds each test module takes in one process on 2 cores (`-n 0`, 2026-12-24). Under xdist
# (`make test`: 2 workers) the modules run longest first, whole, each on the worker that frees up
# first (longest-processing-time scheduling): both workers finish within seconds of each other.
# With work stealing, one idled for a minute or more while the other ran the long module it had
# started last, and a module split between the workers ran its module fixtures twice (test_train's
# pre-training run, test_parallel's 4-device and 2-host subprocesses). Unlisted modules go last.
MODULE_SECONDS = {
    "tests/test_train.py": 185, "tests/test_benchmarks.py": 116, "tests/test_agents.py": 110,
    "tests/test_parallel.py": 71, "tests/test_faults.py": 49, "tests/data/test_pipeline.py": 41,
    "tests/data/test_end_to_end_rlds.py": 32, "tests/test_networks.py": 30,
    "tests/envs/test_mjx.py": 29, "tests/test_selection.py": 28, "tests/test_probes.py": 15,
    "tests/envs/test_generation.py": 14, "tests/test_checkpoints.py": 14,
    "tests/data/test_index.py": 11, "tests/data/test_validate.py": 10,
    "tests/envs/test_demonstrators.py": 9, "tests/test_notebook.py": 8, "tests/test_augment.py": 7,
    "tests/data/test_plan.py": 6, "tests/envs/test_evaluation.py": 6,
    "tests/data/test_integrity.py": 3,
}


def _module(item) -> str:
  return item.nodeid.split("::")[0]


def pytest_collection_modifyitems(config, items):
  """In an xdist worker: the modules in MODULE_SECONDS' order, each one's tests in theirs. (One
  process keeps the collection's order.)"""
  if not hasattr(config, "workerinput"):
    return
  first = {}
  for index, item in enumerate(items):
    first.setdefault(_module(item), index)
  items.sort(key=lambda item: (-MODULE_SECONDS.get(_module(item), 0), first[_module(item)]))


@pytest.hookimpl(optionalhook=True)  # pytest-xdist's hook
def pytest_xdist_make_scheduler(config, log):
  """`--dist worksteal` (`make test`'s) and `--dist loadscope`: whole modules per worker, in the
  collection's order above (see MODULE_SECONDS)."""
  if config.getvalue("dist") not in ("worksteal", "loadscope"):
    return None
  from xdist.scheduler import LoadScopeScheduling
  config.option.loadscopereorder = False  # keep that order, not one by the modules' test counts
  return LoadScopeScheduling(config, log)
