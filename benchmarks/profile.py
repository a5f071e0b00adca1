r"""Where an update step's device time goes: a kernel-level breakdown from a profiler trace.

    python -m benchmarks.profile --settings=paper_shared_fp32,paper_shared_bf16
    python -m benchmarks.profile --settings=tiny --steps=2      # CPU smoke run (host events)

Times --steps_timed untraced steps (median of --repeats), then traces --steps update steps with
`jax.profiler.trace(create_perfetto_trace=True)`, reads the Perfetto JSON it writes and groups
the device's kernel events into categories (convolutions and matrix products, reduction
fusions, elementwise fusions, layout copies, memory transfers), with the top kernels by total
time and the idle share of the step (launch gaps). Takes the same --set switch as
benchmarks.update_step.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import statistics
import tempfile

from absl import app, flags
import jax

from benchmarks import update_step
from benchmarks.common import markdown_table, time_steps, write_json

FLAGS = flags.FLAGS
flags.DEFINE_integer("top", 25, "kernels listed per setting")
flags.DEFINE_string("trace_dir", "", "keep the raw trace here (default: a temporary folder)")
flags.DEFINE_integer("steps_timed", 20, "untraced steps per repeat timed before the trace")

# First match wins; kernel names from cuDNN, cuBLAS, CUTLASS and XLA's own emitters.
CATEGORIES = (
    ("conv/matmul", re.compile(r"xmma|gemm|cutlass|wgmma|conv|cudnn|cublas|implicit|fprop|dgrad|"
                               r"wgrad|sm90_|sm80_|triton_dot|dot", re.I)),
    ("reduction fusion", re.compile(r"reduc", re.I)),
    ("layout copy", re.compile(r"transpose|copy|nhwc|nchw|permute", re.I)),
    ("memcpy/memset", re.compile(r"memcpy|memset", re.I)),
    ("other fusion", re.compile(r"fusion|loop|triton|kernel|scatter|gather|select", re.I)),
)


def category(name: str) -> str:
  for label, pattern in CATEGORIES:
    if pattern.search(name):
      return label
  return "other"


def device_events(trace: dict) -> tuple[list[dict], str]:
  """The kernel events (complete 'X' events on the "Stream" threads) of the first accelerator in
  a Perfetto trace; on a CPU-only trace, the XLA thunk events of the host (so the parser runs
  everywhere)."""
  events = trace["traceEvents"] if isinstance(trace, dict) else trace
  processes = {e["pid"]: e["args"]["name"] for e in events
               if e.get("ph") == "M" and e.get("name") == "process_name"}
  threads = {(e["pid"], e["tid"]): e["args"]["name"] for e in events
             if e.get("ph") == "M" and e.get("name") == "thread_name"}
  devices = sorted(pid for pid, name in processes.items() if "GPU" in name or "TPU" in name)
  if devices:
    pid = devices[0]
    lines = {tid for (p, tid), name in threads.items() if p == pid and name.startswith("Stream")}
    return ([e for e in events if e.get("ph") == "X" and e.get("pid") == pid
             and (not lines or e.get("tid") in lines)], processes[pid])
  host_threads = {tid for (_, tid), name in threads.items()
                  if "XLA" in name and "Client" not in name}
  host = [e for e in events if e.get("ph") == "X" and e.get("tid") in host_threads]
  return host, "host (no accelerator in the trace)"


def busy_time(events: list[dict]) -> float:
  """Length of the union of the events' intervals (microseconds)."""
  total, end = 0.0, float("-inf")
  for start, stop in sorted((e["ts"], e["ts"] + e.get("dur", 0.0)) for e in events):
    if stop <= end:
      continue
    total += stop - max(start, end)
    end = stop
  return total


def summarise(events: list[dict], steps: int, top: int) -> dict:
  """Per-step time by category and the top kernels, from one trace's device events."""
  if not events:
    raise RuntimeError("the trace holds no device events (is the profiler plugin there?)")
  span = max(e["ts"] + e.get("dur", 0.0) for e in events) - min(e["ts"] for e in events)
  by_kernel = collections.defaultdict(lambda: [0.0, 0])
  for e in events:
    entry = by_kernel[e["name"]]
    entry[0] += e.get("dur", 0.0)
    entry[1] += 1
  by_category = collections.Counter()
  for name, (duration, _) in by_kernel.items():
    by_category[category(name)] += duration
  kernel_total = sum(by_category.values())
  busy = busy_time(events)
  per_step = lambda us: us / steps / 1e3  # microseconds in the trace -> ms per step
  return dict(
      span_ms_per_step=per_step(span), busy_ms_per_step=per_step(busy),
      idle_fraction=1.0 - busy / span if span else 0.0,
      kernels_per_step=len(events) / steps,
      categories={label: dict(ms_per_step=per_step(us), share=us / kernel_total)
                  for label, us in by_category.most_common()},
      top_kernels=[dict(name=name[:120], category=category(name), ms_per_step=per_step(us),
                        calls_per_step=count / steps)
                   for name, (us, count) in sorted(by_kernel.items(),
                                                   key=lambda item: -item[1][0])[:top]])


def read_trace(trace_dir: str) -> dict:
  paths = glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True)
  if not paths:
    raise FileNotFoundError(f"no perfetto_trace.json.gz under {trace_dir}")
  with gzip.open(sorted(paths)[-1]) as f:
    return json.load(f)


def profile(name: str, trace_dir: str) -> dict:
  step, state, batch, _ = update_step.build(name, FLAGS.set, FLAGS.seeds, FLAGS.seed_batching)
  # Untraced timing first (it also compiles and warms up), then the trace.
  times, state, _ = time_steps(step, state, batch, steps=FLAGS.steps_timed, repeats=FLAGS.repeats)
  with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
    for _ in range(FLAGS.steps):
      state, metrics = step(state, batch)
    jax.block_until_ready(metrics)
  events, device = device_events(read_trace(trace_dir))
  return dict(setting=name, device=device, overrides=list(FLAGS.set), steps=FLAGS.steps,
              untraced_ms_per_step=1e3 * statistics.median(times),
              **summarise(events, FLAGS.steps, FLAGS.top))


def print_summary(row: dict) -> None:
  print(f"\n## {row['setting']} on {row['device']}  (overrides {row['overrides']})")
  print(f"untraced {row['untraced_ms_per_step']:.2f} ms/step; traced: "
        f"span {row['span_ms_per_step']:.2f} ms/step, kernels busy {row['busy_ms_per_step']:.2f} "
        f"ms/step, idle {100 * row['idle_fraction']:.0f}%, "
        f"{row['kernels_per_step']:.0f} kernels/step")
  print(markdown_table(("category", "ms/step", "share"), [
      (label, f"{c['ms_per_step']:.2f}", f"{100 * c['share']:.0f}%")
      for label, c in row["categories"].items()]))
  print(markdown_table(("kernel", "category", "ms/step", "calls/step"), [
      (k["name"], k["category"], f"{k['ms_per_step']:.3f}", f"{k['calls_per_step']:.0f}")
      for k in row["top_kernels"]]))


def main(argv):
  del argv
  names = update_step.GROUPS.get(FLAGS.settings) or FLAGS.settings.split(",")
  rows = []
  for name in names:
    trace_dir = (os.path.join(FLAGS.trace_dir, name) if FLAGS.trace_dir
                 else tempfile.mkdtemp(prefix=f"profile_{name}_"))
    rows.append(profile(name, trace_dir))
    print_summary(rows[-1])
  write_json(FLAGS.json_out, rows)


if __name__ == "__main__":
  app.run(main)
