"""What every experiment launcher shares: the two flags and the start-up that precedes one call
into the library (multi-host JAX first, then TensorFlow kept off the GPUs)."""

import importlib.util
import json

from absl import app, flags
from ml_collections import config_flags

from ptr_jax import parallel, train


def hide_gpus_from_tensorflow() -> None:
  """Launchers call this first: if TensorFlow is installed, it must not take GPU memory (only
  the tf.data input pipeline uses it, on the CPU)."""
  if importlib.util.find_spec("tensorflow") is None:
    return
  import tensorflow as tf  # pylint: disable=import-outside-toplevel
  tf.config.set_visible_devices([], "GPU")


def experiment_flags(config_help: str, workdir_help: str):
  """Defines --config (an ml_collections file with --config.a.b=value overrides) and --workdir."""
  config = config_flags.DEFINE_config_file("config", None, config_help, lock_config=True)
  workdir = flags.DEFINE_string("workdir", None, workdir_help, required=True)
  flags.mark_flags_as_required(["config"])
  return config, workdir


def start(argv, config) -> None:
  """Refuses stray arguments, starts jax.distributed when config.mesh asks for several hosts
  (before any other jax call) and hides the GPUs from TensorFlow."""
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  if "mesh" in config:
    parallel.initialize_distributed(config.mesh)
  hide_gpus_from_tensorflow()


def run_phase(argv, config, workdir: str, phase: str) -> None:
  """`launch.pretrain` / `launch.finetune`: one training phase of one experiment."""
  start(argv, config)
  result = train.run(config, workdir, phase)
  print(json.dumps({"phase": phase, "step": result.step, "workdir": result.workdir}))
