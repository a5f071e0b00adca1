"""Data-parallel weak scaling: a fixed batch per device over 1, 2, 4 ... devices, for the CQL
update alone and for the whole training loop, in one process or in several (multi-host JAX).

    python -m benchmarks.scaling --devices=1,2,4                # the paper's setting, both measures
    python -m benchmarks.scaling --settings=sim --devices=1,2,4  # the simulated table's learner
    python -m benchmarks.scaling --devices=1,2 --processes=2 --measure=loop  # + 2 processes x 1 GPU
    XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu \\
        python -m benchmarks.scaling --settings=tiny --devices=1,2,4 --updates_per_dispatch=1 \\
        --loop_steps=20 --log_every=5                            # a CPU smoke run

For each device count N the global batch is N x the per-device batch, split over a 1-D "data"
mesh (ptr_jax.parallel); the state is replicated. "update": the jitted data-parallel update on
random batches already on the devices (the step and its gradient all-reduce alone). "loop":
`train.train` with config.mesh over N devices on random data of the simulator's shape
(`benchmarks.loop`: device-resident rows sampled on the devices, or with --placement=host
batches gathered on the host; K updates per dispatch, metrics every --log_every steps, one
checkpoint at the end of each phase), both phases. Efficiency = samples/s at N / (N x samples/s
at 1) of the same measure, phase and placement.

--processes=P > 1 starts P copies of this script as one multi-host JAX run on this host
(jax.distributed over localhost; for N devices each process sees N / P of the first N cards,
CUDA_VISIBLE_DEVICES), which measure the loop on those N devices through the multi-host data
path (each process feeds its share of every global batch, gathered on the host: device-resident
data is single-host); this process then measures the same device counts alone, with
--placement=host too, to compare.

Forced host devices on CPU share the same cores, so a CPU run checks that the script works, not
how it scales.
"""

from __future__ import annotations

import functools
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile

from absl import app, flags
import jax
import numpy as np

from benchmarks import loop
from benchmarks.common import markdown_table, random_batch, time_steps, write_json
from benchmarks.settings import SETTINGS, agent_config
from ptr_jax import parallel
from ptr_jax.agents import cql

FLAGS = flags.FLAGS
flags.DEFINE_string("settings", "paper", "paper | sim | tiny, or a benchmarks.settings name")
flags.DEFINE_enum("dtype", "bfloat16", ["float32", "bfloat16"],
                  "compute dtype of the paper and sim settings")
flags.DEFINE_list("devices", ["1", "2", "4"], "device counts to measure (<= jax.device_count())")
flags.DEFINE_list("measure", ["update", "loop"], "update, loop or both")
flags.DEFINE_integer("per_device_batch", 0, "rows per device; 0 = the setting's batch")
flags.DEFINE_integer("steps", 30, "update: timed steps per repeat")
flags.DEFINE_integer("repeats", 3, "update: timed repeats (the median is reported)")
flags.DEFINE_integer("loop_steps", 300, "loop: updates per phase")
flags.DEFINE_integer("log_every", 50, "loop: steps between metric writes (the rate's intervals)")
flags.DEFINE_integer("updates_per_dispatch", 10, "loop: updates per jitted dispatch")
flags.DEFINE_enum("placement", "", ["", "device", "host"],
                  "loop: where batches are gathered; '' = device on one process, host on several "
                  "(device-resident data is single-host)")
flags.DEFINE_integer("prior_steps", 20_000, "loop: steps of the random prior dataset")
flags.DEFINE_integer("target_steps", 400, "loop: steps of the random target dataset")
flags.DEFINE_integer("processes", 1, "> 1: the loop as one multi-host run of this many processes")
flags.DEFINE_integer("process_id", -1, "internal: this process's index in a --processes run")
flags.DEFINE_string("coordinator", "", "internal: host:port of process 0 in a --processes run")
flags.DEFINE_string("workdir", "", "loop: where the runs write (default: a temporary directory)")
flags.DEFINE_string("json_out", "", "also write the rows as JSON here")

# --settings shorthands: the paper's (independent critic encoders, as the issue measures) and the
# simulated table's learner (ResNet-18 at 128x128, one critic encoder), in --dtype.
SHORTHANDS = {"paper": "paper_independent", "sim": "sim128_resnet18_shared"}


def setting_name() -> str:
  """The benchmarks.settings name --settings and --dtype select; a UsageError if none."""
  name = FLAGS.settings
  if name in SHORTHANDS:
    name = f"{SHORTHANDS[name]}_{'bf16' if FLAGS.dtype == 'bfloat16' else 'fp32'}"
  if name not in SETTINGS:
    raise app.UsageError(f"--settings must be one of {sorted(SHORTHANDS)} or a benchmarks.settings "
                         f"name {sorted(SETTINGS)}, got {FLAGS.settings!r}")
  return name


def measure_update(name: str, num_devices: int, per_device_batch: int) -> list[dict]:
  """The data-parallel update on `num_devices` devices: one row, its median rate."""
  config = agent_config(name)
  image_size = SETTINGS[name][1]
  mesh = parallel.make_mesh(num_devices)
  global_batch = random_batch(np.random.default_rng(0), per_device_batch * num_devices, image_size)
  state = parallel.put_state(cql.create(config, jax.random.key(0), global_batch), mesh)
  batch = parallel.shard_batch(global_batch, mesh)
  step = parallel.jit_update(functools.partial(cql.update, config=config), mesh, state)
  times, state, metrics = time_steps(step, state, batch, steps=FLAGS.steps,
                                     repeats=FLAGS.repeats)  # the warm-up compiles
  if not np.isfinite(float(metrics["critic_loss"])):
    raise FloatingPointError(f"{num_devices} devices: non-finite critic loss")
  seconds = statistics.median(times)
  return [dict(measure="update", phase="", placement="device", steps_per_s=1.0 / seconds,
               ms_per_step=1e3 * seconds, spread_ms=1e3 * (max(times) - min(times)))]


def measure_loop(name: str, num_devices: int, per_device_batch: int, mesh: dict,
                 datasets) -> list[dict]:
  """Both phases of the training loop on `num_devices` devices over `datasets` (prior, target,
  vocab: `loop.random_datasets`): one row per phase (on several processes, process 0's; the
  others return none)."""
  root = os.path.join(FLAGS.workdir or tempfile.mkdtemp(prefix="scaling_"),
                      f"{num_devices}_devices_{jax.process_count()}_processes")
  placement = FLAGS.placement or ("host" if FLAGS.processes > 1 else "device")
  config = loop.experiment(name, 0, steps=FLAGS.loop_steps, log_every=FLAGS.log_every,
                           checkpoint_every=FLAGS.loop_steps,
                           updates_per_dispatch=FLAGS.updates_per_dispatch, placement=placement,
                           batch_size=per_device_batch * num_devices, mesh=mesh)
  rows = []
  for phase, rate, first_interval, _, seconds in loop.time_phases([config], *datasets, root):
    if rate is not None:
      rows.append(dict(measure="loop", phase=phase, placement=placement, steps_per_s=rate,
                       ms_per_step=1e3 / rate, first_interval_seconds=first_interval,
                       phase_seconds=seconds))
  return rows


def visible_gpus() -> list[str]:
  """This host's NVIDIA GPUs by index (`nvidia-smi -L`; none without it), found without starting
  JAX here: a parent that started it would hold the cards' memory that its processes need."""
  try:
    listing = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, check=True)
  except (OSError, subprocess.CalledProcessError):
    return []
  gpus = [str(i) for i, line in enumerate(listing.stdout.splitlines()) if line.startswith("GPU ")]
  visible = os.environ.get("CUDA_VISIBLE_DEVICES")
  return [gpu for gpu in visible.split(",") if gpu] if visible is not None else gpus


def run_processes(count: int) -> list[dict]:
  """The loop on `count` devices as one multi-host run of --processes copies of this script on
  this host; the rows of process 0."""
  with socket.socket() as probe:  # a free port for the coordinator
    probe.bind(("localhost", 0))
    port = probe.getsockname()[1]
  gpus = visible_gpus()
  if count % FLAGS.processes:
    raise app.UsageError(f"--devices={count} is not a multiple of --processes={FLAGS.processes}")
  if gpus and len(gpus) < count:
    raise app.UsageError(f"--devices={count} over {FLAGS.processes} processes: {len(gpus)} GPUs "
                         "visible")
  per_process = count // FLAGS.processes  # the first `count` GPUs, split in process order
  # This command's flags, then what each process overrides (absl keeps a flag's last value).
  flags_out = [*sys.argv[1:], f"--devices={count}", "--measure=loop",
               f"--coordinator=localhost:{port}",
               f"--workdir={FLAGS.workdir or tempfile.mkdtemp(prefix='scaling_')}"]
  children = []
  for index in range(FLAGS.processes):
    env = dict(os.environ)
    if gpus:
      env["CUDA_VISIBLE_DEVICES"] = ",".join(gpus[index * per_process:(index + 1) * per_process])
    else:  # CPU: forced host devices, as many per process
      kept = [flag for flag in env.get("XLA_FLAGS", "").split()
              if not flag.startswith("--xla_force_host_platform_device_count")]
      env["XLA_FLAGS"] = " ".join(kept + [f"--xla_force_host_platform_device_count={per_process}"])
    children.append(subprocess.Popen(
        [sys.executable, "-m", "benchmarks.scaling", *flags_out, f"--process_id={index}"],
        env=env, stdout=subprocess.PIPE, text=True))
  outputs = [child.communicate()[0] for child in children]
  for index, child in enumerate(children):
    if child.returncode:
      raise RuntimeError(f"process {index} of {FLAGS.processes} exited {child.returncode}")
  return json.loads(outputs[0].strip().splitlines()[-1])


def main(argv):
  del argv
  name = setting_name()
  if FLAGS.process_id >= 0:  # one process of a --processes run: multi-host JAX first
    # CPU devices' collectives across processes (no effect on GPUs); asking the backend which
    # platform it is would start it, which must wait for jax.distributed.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    parallel.initialize_distributed(dict(multi_host=True, coordinator_address=FLAGS.coordinator,
                                         num_processes=FLAGS.processes,
                                         process_id=FLAGS.process_id))
  per_device_batch = FLAGS.per_device_batch or SETTINGS[name][2]
  counts = [int(count) for count in FLAGS.devices]
  unknown = set(FLAGS.measure) - {"update", "loop"}
  if unknown:
    raise app.UsageError(f"--measure takes update and loop, got {sorted(unknown)}")
  rows = []
  if FLAGS.processes > 1 and FLAGS.process_id < 0:  # the processes' rows first, then this one's
    rows = [row for count in counts if count >= FLAGS.processes
            for row in run_processes(count)]
  if max(counts) > jax.device_count():
    raise app.UsageError(f"--devices asks for {max(counts)} devices but {jax.device_count()} "
                         "are visible (on CPU set XLA_FLAGS=--xla_force_host_platform_device_"
                         "count=N)")
  print(f"devices: {jax.devices()}  jax {jax.__version__}  {name}  {per_device_batch} per "
        f"device  {jax.process_count()} process(es)", file=sys.stderr, flush=True)
  datasets = (loop.random_datasets(SETTINGS[name][1], FLAGS.prior_steps, FLAGS.target_steps)
              if "loop" in FLAGS.measure else None)  # once: every device count trains on them
  for count in counts:
    mesh = dict(num_devices=0 if jax.process_count() > 1 else count)
    found = ((measure_update(name, count, per_device_batch) if "update" in FLAGS.measure
              else []) + (measure_loop(name, count, per_device_batch, mesh, datasets)
                          if "loop" in FLAGS.measure else []))
    for row in found:
      row.update(devices=count, processes=jax.process_count(),
                 device_kind=jax.devices()[0].device_kind)
      print(json.dumps(row), file=sys.stderr, flush=True)
    rows += found
  if FLAGS.process_id >= 0:  # a child: its rows go to the parent as the last stdout line
    if FLAGS.process_id == 0:
      print(json.dumps(rows), flush=True)
    return
  architecture, image_size = SETTINGS[name][:2]
  for row in rows:
    row.update(setting=name, architecture=architecture, image=image_size,
               per_device_batch=per_device_batch, global_batch=per_device_batch * row["devices"],
               samples_per_s=row["steps_per_s"] * per_device_batch * row["devices"])
  for row in rows:  # against the single-device row of the same measure and phase
    base = next((other for other in rows if other["devices"] == 1 and other["processes"] == 1
                 and all(other[key] == row[key] for key in ("measure", "phase", "placement"))),
                None)
    if base is not None:
      row["efficiency"] = row["samples_per_s"] / (row["devices"] * base["samples_per_s"])
  header = ("measure", "phase", "placement", "devices", "processes", "global batch", "steps/s",
            "samples/s", "efficiency")
  print(markdown_table(header, [
      (r["measure"], r["phase"] or "-", r["placement"], r["devices"], r["processes"],
       r["global_batch"],
       f"{r['steps_per_s']:.2f}", f"{r['samples_per_s']:.0f}",
       f"{100 * r['efficiency']:.0f}%" if "efficiency" in r else "n/a (no 1-device row)")
      for r in rows]))
  write_json(FLAGS.json_out, rows)


if __name__ == "__main__":
  app.run(main)
