"""The benchmark helpers that turn traces and flags into numbers (no timing is asserted)."""

import json
import os
import re
import subprocess
import sys

import ml_collections
import pytest
from absl import flags

from benchmarks import common, profile, update_step


def _trace():
  """A Perfetto trace with a GPU process (two streams and a non-kernel line) and a host."""
  meta = lambda pid, tid, kind, name: {"ph": "M", "pid": pid, "tid": tid, "name": kind,
                                       "args": {"name": name}}
  kernel = lambda tid, name, ts, dur: {"ph": "X", "pid": 7, "tid": tid, "name": name, "ts": ts,
                                       "dur": dur}
  return {"traceEvents": [
      meta(7, 0, "process_name", "/device:GPU:0"), meta(1, 0, "process_name", "/host:CPU"),
      meta(7, 1, "thread_name", "Stream #13(Compute)"),
      meta(7, 2, "thread_name", "Stream #14(MemcpyD2D)"),
      meta(7, 3, "thread_name", "XLA Modules"),
      kernel(1, "sm90_xmma_fprop_implicit_gemm_tf32", 0.0, 60.0),
      kernel(1, "input_reduce_fusion_3", 60.0, 20.0),
      kernel(2, "memcpy128", 70.0, 20.0),          # overlaps the reduction by 10
      kernel(1, "loop_add_fusion", 150.0, 50.0),   # after a 60-long gap
      kernel(3, "jit_update", 0.0, 200.0),         # a module span, not a kernel
      {"ph": "X", "pid": 1, "tid": 9, "name": "PjitFunction(update)", "ts": 0.0, "dur": 300.0}]}


def test_profile_groups_gpu_kernels_and_finds_idle_time():
  events, device = profile.device_events(_trace())
  assert device == "/device:GPU:0" and len(events) == 4  # streams only
  assert profile.busy_time(events) == pytest.approx(140.0)  # [0, 90] and [150, 200]
  row = profile.summarise(events, steps=2, top=2)
  assert row["span_ms_per_step"] == pytest.approx(0.1)  # 200 us over 2 steps
  assert row["idle_fraction"] == pytest.approx(0.3)
  assert row["kernels_per_step"] == 2
  assert list(row["categories"]) == ["conv/matmul", "other fusion", "reduction fusion",
                                     "memcpy/memset"]
  assert row["categories"]["conv/matmul"]["share"] == pytest.approx(60 / 150)
  assert [k["name"] for k in row["top_kernels"]] == ["sm90_xmma_fprop_implicit_gemm_tf32",
                                                     "loop_add_fusion"]
  with pytest.raises(RuntimeError, match="no device events"):
    profile.summarise([], steps=1, top=1)


def test_profile_falls_back_to_host_thunks_without_an_accelerator():
  trace = {"traceEvents": [
      {"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/host:CPU"}},
      {"ph": "M", "pid": 1, "tid": 4, "name": "thread_name", "args": {"name": "tf_XLAEigen/1"}},
      {"ph": "M", "pid": 1, "tid": 5, "name": "thread_name", "args": {"name": "python"}},
      {"ph": "X", "pid": 1, "tid": 4, "name": "fusion.1", "ts": 0.0, "dur": 5.0},
      {"ph": "X", "pid": 1, "tid": 5, "name": "PjitFunction(f)", "ts": 0.0, "dur": 9.0}]}
  events, device = profile.device_events(trace)
  assert device.startswith("host") and [e["name"] for e in events] == ["fusion.1"]


def test_config_overrides_parse_literals_and_refuse_bad_input():
  config = ml_collections.ConfigDict(dict(encoder=dict(norm="group", num_groups=4),
                                          augment=dict(enabled=True), lr=3e-4,
                                          cql=dict(target_q_range=())))
  common.apply_overrides(config, ["encoder.norm=none", "encoder.num_groups=8",
                                  "augment.enabled=False", "lr=1e-3",
                                  "cql.target_q_range=(-10.0, 100.0)"])
  assert (config.encoder.norm, config.encoder.num_groups, config.augment.enabled) == (
      "none", 8, False)
  assert config.lr == 1e-3 and config.cql.target_q_range == (-10.0, 100.0)
  with pytest.raises(flags.Error, match="Missing value"):
    common.apply_overrides(config, ["encoder.norm"])
  with pytest.raises(flags.Error, match="num_groups"):
    common.apply_overrides(config, ["encoder.num_groups=eight"])
  with pytest.raises(KeyError):
    common.apply_overrides(config, ["encoder.missing.leaf=1"])


def test_update_step_counts_flops_in_a_cpu_child_process_as_in_process():
  def in_process(overrides):
    step, state, batch, _ = update_step.build("tiny", overrides)
    return update_step.lowered_flops(step.lower(state, batch))

  fewer = ["cql.num_sampled_actions=2"]
  fewer_flops = in_process(fewer)  # a count of the lowered program: the same every time
  assert 0 < fewer_flops != pytest.approx(in_process([]))
  child = update_step.start_cpu_count("tiny", 1, fewer)
  assert update_step.finish_cpu_count(*child) == pytest.approx(fewer_flops)
  with pytest.raises(RuntimeError, match="CPU FLOP count failed"):
    update_step.finish_cpu_count(*update_step.start_cpu_count("no_such_setting", 1, []))


def test_seeds_unrolled_do_the_vmapped_update_with_dense_convolutions():
  def lowered(seeds, batching="vmap"):
    step, state, batch, _ = update_step.build("tiny", seeds=seeds, seed_batching=batching)
    return step.lower(state, batch)

  def groups(low):  # (feature_group_count, batch_group_count) of every convolution
    count = lambda name, conv: int((re.findall(rf"{name} = (\d+)", conv) or [1])[0])
    return sorted((count("feature_group_count", conv), count("batch_group_count", conv))
                  for conv in re.findall(r"stablehlo\.convolution.*", low.as_text()))

  one = groups(lowered(1))   # the tiny critics' own ensemble vmap already groups some
  vmapped, unrolled = lowered(2), lowered(2, "unroll")
  # vmap folds the 2 seeds into the groups of every convolution; unroll writes each seed's out.
  assert groups(vmapped) == sorted((2 * f, b) if b == 1 else (f, 2 * b) for f, b in one)
  assert groups(unrolled) == sorted(one + one)
  assert update_step.lowered_flops(unrolled) == pytest.approx(
      update_step.lowered_flops(vmapped), rel=1e-3)
  with pytest.raises(ValueError, match="seed_batching must be one of"):
    update_step.build("tiny", seeds=2, seed_batching="loop")


def test_markdown_table_and_json_rows(tmp_path):
  from benchmarks import common
  assert common.markdown_table(("a", "b"), [(1, "x"), ("2", 3.5)]) == (
      "| a | b |\n|---|---|\n| 1 | x |\n| 2 | 3.5 |")
  path = tmp_path / "rows.json"
  common.write_json(str(path), [{"a": 1}])
  assert path.read_text().replace(" ", "").replace("\n", "") == '[{"a":1}]'
  common.write_json("", [{"a": 1}])  # no --json_out: nothing written


def test_card_share_counts_only_the_steps_that_every_process_shared_the_card_for(tmp_path):
  from benchmarks import card_share
  from ptr_jax import metrics_writer
  import numpy as np
  # Process a logs 10 steps/s from t = 100 to 160; b compiles longer and logs 5 steps/s from
  # t = 120 to 200. Both train from 120 to 160: a makes 400 steps there, b 200.
  a = (np.array([100.0, 110, 130, 160]), np.array([50.0, 150, 350, 650]))
  b = (np.array([120.0, 140, 200]), np.array([50.0, 150, 450]))
  rate = card_share.shared_rate([a, b])
  assert rate["window_seconds"] == 40.0 and rate["processes"] == 2
  assert rate["per_process_steps_per_s"] == pytest.approx([10.0, 5.0])
  assert rate["steps_per_s"] == pytest.approx(15.0)
  # b starting after a finished: no shared window, said so.
  with pytest.raises(ValueError, match="never trained at the same time"):
    card_share.shared_rate([a, (b[0] + 100, b[1])])
  # The rows come from each process's seed-0 metrics; a phase that never logged is named.
  for name, (times, steps) in {"a": a, "b": b}.items():
    path = tmp_path / name / "seed_0" / "pretrain" / metrics_writer.JSONL_FILE
    path.parent.mkdir(parents=True)
    path.write_text("".join(f'{{"step": {s}, "time": {t}}}\n' for t, s in zip(times, steps)))
  curves = [card_share.progress(str(tmp_path / name), "pretrain") for name in "ab"]
  assert card_share.shared_rate(curves)["steps_per_s"] == pytest.approx(15.0)
  with pytest.raises(FileNotFoundError, match="did the process reach its finetune"):
    card_share.progress(str(tmp_path / "a"), "finetune")


def test_scaling_times_the_loop_in_one_process_and_in_two(tmp_path):
  # The CPU smoke run of benchmarks.scaling's loop measure: 1 and 2 forced devices in this
  # process, then 2 devices as two jax.distributed processes of one each (the multi-host path).
  out = tmp_path / "rows.json"
  env = dict(os.environ, JAX_PLATFORMS="cpu",
             XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") +
                        " --xla_force_host_platform_device_count=2").strip())
  done = subprocess.run(
      [sys.executable, "-m", "benchmarks.scaling", "--settings=tiny", "--devices=1,2",
       "--processes=2", "--measure=loop", "--updates_per_dispatch=1", "--loop_steps=10",
       "--log_every=5", "--prior_steps=400", "--target_steps=80", f"--workdir={tmp_path}",
       f"--json_out={out}"], env=env, capture_output=True, text=True, timeout=600,
      cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  assert done.returncode == 0, done.stderr[-3000:]
  rows = json.loads(out.read_text())
  runs = sorted((row["devices"], row["processes"], row["phase"]) for row in rows)
  assert runs == [(devices, processes, phase) for devices, processes in ((1, 1), (2, 1), (2, 2))
                  for phase in ("finetune", "pretrain")]
  for row in rows:
    assert row["placement"] == "host"  # the processes' data path, on every row to compare
    assert row["global_batch"] == 8 * row["devices"]
    assert row["samples_per_s"] == pytest.approx(row["steps_per_s"] * row["global_batch"])
    base = next(other for other in rows if (other["devices"], other["phase"]) == (1, row["phase"]))
    assert row["efficiency"] == pytest.approx(
        row["samples_per_s"] / (row["devices"] * base["samples_per_s"]))
  assert "| loop | pretrain | host | 2 | 2 | 16 |" in done.stdout
