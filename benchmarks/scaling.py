"""Data-parallel weak scaling of the CQL update: a fixed batch per device over 1, 2, 4 ... devices.

    python -m benchmarks.scaling --devices=1,2,4                 # ResNet-34, 128x128, 64 per device
    XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu \\
        python -m benchmarks.scaling --settings=tiny --devices=1,2,4   # a CPU smoke run

For each device count N the global batch is N * per-device batch, split over a 1-D "data" mesh
(ptr_jax.parallel); the state is replicated and the step is the same jitted update as on one
device. Scaling efficiency = samples/s at N / (N * samples/s at 1), i.e. steps/s(N) / steps/s(1);
issue 6 targets >= 90% at 4 GPUs for ResNet-34 at 128x128. Batches are random but realistic and
already on the devices, so the numbers measure the update step and its gradient all-reduce alone.
Forced host devices on CPU share the same cores, so a CPU run checks that the script works, not how
it scales.
"""

from __future__ import annotations

import functools
import json
import statistics

from absl import app, flags
import jax
import numpy as np

from ptr_jax import parallel
from benchmarks.common import markdown_table, random_batch, time_steps, write_json
from ptr_jax.agents import configs, cql

FLAGS = flags.FLAGS
flags.DEFINE_string("settings", "paper", "paper | tiny")
flags.DEFINE_list("devices", ["1", "2", "4"], "device counts to measure (<= jax.device_count())")
flags.DEFINE_integer("per_device_batch", 0, "rows per device; 0 = the setting's default")
flags.DEFINE_bool("share_encoder", False, "one encoder for both critics (the authors' layout)")
flags.DEFINE_enum("dtype", "bfloat16", ["float32", "bfloat16"], "compute dtype")
flags.DEFINE_integer("steps", 30, "timed steps per repeat")
flags.DEFINE_integer("repeats", 3, "timed repeats (the median is reported)")
flags.DEFINE_string("json_out", "", "also write the rows as JSON here")

# name: (architecture, image size, per-device batch)
SETTINGS = {"paper": ("resnet34", 128, 64), "tiny": ("small_conv", 32, 8)}


def measure(config, num_devices: int, per_device_batch: int, image_size: int) -> dict:
  """Median seconds per step of the data-parallel update on `num_devices` devices."""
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
  return dict(devices=num_devices, per_device_batch=per_device_batch,
              global_batch=per_device_batch * num_devices, steps_per_s=1.0 / seconds,
              ms_per_step=1e3 * seconds, spread_ms=1e3 * (max(times) - min(times)),
              samples_per_s=per_device_batch * num_devices / seconds)


def main(argv):
  del argv
  if FLAGS.settings not in SETTINGS:
    raise app.UsageError(f"--settings must be one of {sorted(SETTINGS)}, got {FLAGS.settings!r}")
  architecture, image_size, per_device_batch = SETTINGS[FLAGS.settings]
  per_device_batch = FLAGS.per_device_batch or per_device_batch
  counts = [int(count) for count in FLAGS.devices]
  if max(counts) > jax.device_count():
    raise app.UsageError(f"--devices asks for {max(counts)} devices but {jax.device_count()} are "
                         "visible (on CPU set XLA_FLAGS=--xla_force_host_platform_device_count=N)")
  config = configs.cql_config(architecture)
  config.critic.share_encoder = FLAGS.share_encoder
  config.compute_dtype = FLAGS.dtype
  print(f"devices: {jax.devices()}  jax {jax.__version__}  {architecture} {image_size}x"
        f"{image_size}  {per_device_batch} per device  {FLAGS.dtype}"
        f"{'  shared encoder' if FLAGS.share_encoder else ''}")
  rows = []
  for count in counts:
    row = measure(config, count, per_device_batch, image_size)
    row.update(architecture=architecture, image=image_size, dtype=FLAGS.dtype,
               share_encoder=FLAGS.share_encoder, device_kind=jax.devices()[0].device_kind)
    rows.append(row)
    print(json.dumps(row), flush=True)
  base = next((r for r in rows if r["devices"] == 1), None)
  header = ("devices", "global batch", "steps/s", "ms/step", "samples/s", "efficiency")
  for r in rows:
    if base is not None:
      r["efficiency"] = r["samples_per_s"] / (r["devices"] * base["samples_per_s"])
  print(markdown_table(header, [
      (r["devices"], r["global_batch"], f"{r['steps_per_s']:.2f}", f"{r['ms_per_step']:.1f}",
       f"{r['samples_per_s']:.0f}",
       f"{100 * r['efficiency']:.0f}%" if "efficiency" in r else "n/a (no 1-device row)")
      for r in rows]))
  write_json(FLAGS.json_out, rows)


if __name__ == "__main__":
  app.run(main)
