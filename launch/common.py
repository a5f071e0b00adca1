"""What every experiment launcher shares: the two flags, the start-up that precedes one call
into the library (multi-host JAX first, then TensorFlow kept off the GPUs), and `run`, which
ends every refusal with exit status 1 and one last line that says what to do."""

import functools
import importlib.util
import json
import sys
import traceback

from absl import app, flags
from ml_collections import config_flags

from ptr_jax import checkpoint_writer, checkpoints, parallel, train, workdir_lock

_TRACEBACK = flags.DEFINE_bool(
    "traceback", False, "Also print the Python traceback of a refusal (a bad config, an "
    "unfinished or damaged run, a full disk, ...) above its message; other errors always print "
    "theirs.")

# What a launcher refuses with: the message names the value, the path and what to do, so a
# traceback would only bury it (ImportError: an optional dependency the config asks for, such as
# TensorFlow for RLDS data or wandb). Any other exception is a bug and keeps its traceback.
REFUSALS = (ValueError, OSError, ImportError, train.NonFiniteMetricsError,
            checkpoints.DamagedCheckpointError, workdir_lock.WorkdirLockedError)
EXIT_REFUSED, EXIT_ERROR, EXIT_INTERRUPTED, EXIT_TERMINATED = 1, 2, 130, 143


def _show_traceback() -> bool:
  return flags.FLAGS.is_parsed() and _TRACEBACK.value


def _exit(message: str, status: int) -> None:
  """Prints `message` as the last lines on stderr, the first line last (a multi-line message
  lists its details first, then says what they are), and exits with `status`."""
  sys.stdout.flush()
  lines = message.strip().splitlines() or [""]
  for line in lines[1:]:
    print(line, file=sys.stderr)
  summary = lines[0].rstrip(":") + (" (listed above)" if len(lines) > 1 else "")
  print(f"error: {summary}", file=sys.stderr, flush=True)
  sys.exit(status)


def guarded(main):
  """`main` with its failures turned into exit statuses: a refusal (`REFUSALS`) exits 1 with
  its message as the last line (its traceback above it with --traceback), any other error
  exits 2 with its traceback and a last line naming it, Ctrl-C exits 130, and SIGTERM during
  training exits 143 once the interim checkpoint is written."""
  @functools.wraps(main)
  def guarded_main(argv):
    try:
      return main(argv)
    except app.UsageError:  # absl prints the usage and exits 1
      raise
    except KeyboardInterrupt:
      _exit("interrupted: re-run the same command to resume from the latest checkpoint",
            EXIT_INTERRUPTED)
    except checkpoint_writer.Terminated as error:  # SIGTERM, after an interim checkpoint
      _exit(str(error), EXIT_TERMINATED)
    except REFUSALS as error:
      if _show_traceback():
        traceback.print_exc()
      _exit(str(error), EXIT_REFUSED)
    except Exception as error:  # pylint: disable=broad-except
      traceback.print_exc()
      _exit(f"unexpected {type(error).__name__} (a bug? the traceback is above): {error}",
            EXIT_ERROR)
  return guarded_main


def run(main) -> None:
  """What each launcher's `if __name__ == "__main__"` calls: absl's app.run of `guarded(main)`,
  with a --config.a.b override of a field the config lacks (or of the wrong type) refused in one
  line naming the flag, before main."""
  app.run(guarded(main), flags_parser=_parse_flags)


def _parse_flags(argv):
  try:
    return app.parse_flags_with_usage(argv)
  except (AttributeError, KeyError, TypeError) as error:
    # ml_collections raises these, naming only the last key, while it applies an override.
    name = str(error).strip("'\"")
    overrides = [arg.split("=")[0] for arg in argv[1:] if arg.startswith("--config.")]
    named = [flag for flag in overrides if flag.split(".")[-1] == name] or overrides
    _exit(f"{' / '.join(named) or 'a --config override'}: the config has no field {name!r} "
          f"there, or the value's type does not fit it ({type(error).__name__}: {error})",
          EXIT_REFUSED)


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


def run_phase(phase: str) -> None:
  """The whole of `launch.pretrain` / `launch.finetune`: --config and --workdir, then one
  training phase of one experiment (`train.run`), its last step printed as JSON."""
  config, workdir = experiment_flags(
      "Experiment config file, e.g. experiments/configs/ptr_sim.py:ptr",
      "Experiment directory (one per method and seed).")

  def main(argv):
    start(argv, config.value)
    result = train.run(config.value, workdir.value, phase)
    print(json.dumps({"phase": phase, "step": result.step, "workdir": result.workdir}))
  run(main)
