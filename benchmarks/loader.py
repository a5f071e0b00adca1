"""tf.data loader throughput vs the raw JPEG decode+resize ceiling, on a generated bridge dataset.

  python -m benchmarks.loader [--data_dir=/tmp/ptr_loader_bench] [--episodes=128] [--batches=30]

1. Generates (once, in a child process, so its memory does not count) a bridge_dataset-layout
   dataset: 256x256 JPEG frames, image_0 real and image_1..3 zero-padded, 35-step episodes.
2. Ceiling: decodes and resizes (256 -> 128, `rlds_io.decode_and_resize`, the pipeline's own
   function) the 2 * B frames that one batch of B transitions needs, on one thread in one
   tf.function, and reports the rate as transitions/s per core (2 frames per transition).
3. Pipeline: `RldsTransitionSource` with batch 256 and 128x128 output for each thread count,
   timed over --batches batches after warm-up (shuffle buffer full). "Per core" is measured as
   transitions per CPU-second of the whole process (all threads: reading, parsing, labelling,
   decoding, the numpy hand-off), compared with the ceiling's transitions per CPU-second.
4. Peak RAM: the process's resident set, sampled every 20 ms while the pipeline runs, and its
   increase over the resident set before the pipeline started.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import threading
import time

import numpy as np
from absl import app, flags

_DATA_DIR = flags.DEFINE_string("data_dir", "/tmp/ptr_loader_bench", "Where the dataset lives.")
_EPISODES = flags.DEFINE_integer("episodes", 128, "Episodes to generate (35 steps each).")
_BATCHES = flags.DEFINE_integer("batches", 30, "Timed batches per pipeline configuration.")
_BATCH_SIZE = flags.DEFINE_integer("batch_size", 256, "Transitions per batch.")
_THREADS = flags.DEFINE_list("threads", ["1", "2"], "Pipeline thread counts to measure.")
_SHUFFLE_BUFFER = flags.DEFINE_integer("shuffle_buffer", 4096, "Transitions in the shuffle buffer.")

DATASET = "bench_bridge"
STEPS = 35
STORED_SIZE = 256
OUTPUT_SIZE = 128


def _synthetic_frames(rng: np.random.Generator, length: int) -> np.ndarray:
  """(length, 256, 256, 3) uint8 scenes: a lit table, a moving object, mild sensor noise."""
  y, x = np.mgrid[0:STORED_SIZE, 0:STORED_SIZE].astype(np.float32)
  table = np.stack([90 + 60 * np.sin(x / 23) * np.cos(y / 31), 80 + y / 4, 70 + x / 5], -1)
  frames = np.empty((length, STORED_SIZE, STORED_SIZE, 3), np.uint8)
  center = rng.uniform(60, 196, 2)
  for step in range(length):
    center = np.clip(center + rng.normal(0, 4, 2), 20, 236)
    blob = np.exp(-((x - center[0]) ** 2 + (y - center[1]) ** 2) / 300.0)[..., None]
    frame = table * (1 - blob) + np.array([220, 40, 40]) * blob + rng.normal(0, 3, table.shape)
    frames[step] = np.clip(frame, 0, 255).astype(np.uint8)
  return frames


def _generate(data_dir: str, episodes: int) -> None:
  from ptr_jax.data import Episode, make_file_path, write_rlds_dataset
  rng = np.random.default_rng(0)
  data = []
  for episode_id in range(episodes):
    states = rng.uniform(-0.3, 0.3, (STEPS, 7)).astype(np.float32)
    actions = rng.uniform(-0.05, 0.05, (STEPS, 7)).astype(np.float32)
    actions[:, 6] = rng.integers(0, 2, STEPS)
    data.append(Episode(
        images={"image_0": _synthetic_frames(rng, STEPS)}, states=states, actions=actions,
        language_instruction=f"put object {episode_id % 8} in the pot",
        file_path=make_file_path("bridge_data_v2", f"toykitchen{episode_id % 4}", "pnp",
                                 f"{episode_id:03d}", "train"),
        episode_id=episode_id))
  write_rlds_dataset(data, data_dir, DATASET, image_size=STORED_SIZE, overwrite=True)


def _resident_bytes() -> int:
  with open("/proc/self/statm") as file:
    return int(file.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class _PeakMemory:
  """Samples the resident set size in a background thread."""

  def __enter__(self):
    self.peak, self._running = _resident_bytes(), True
    self._thread = threading.Thread(target=self._sample, daemon=True)
    self._thread.start()
    return self

  def _sample(self):
    while self._running:
      self.peak = max(self.peak, _resident_bytes())
      time.sleep(0.02)

  def __exit__(self, *exc):
    self._running = False
    self._thread.join()


def _ceiling(tf, builder_dir: str, batch_size: int) -> tuple[float, float, float]:
  """Decode+resize of the 2 * batch_size frames of a batch on one thread: (transitions per
  second, transitions per CPU-second, mean stored JPEG size in bytes)."""
  from ptr_jax.data import rlds_io
  builder = rlds_io.open_builder(builder_dir)
  episodes = rlds_io.episode_dataset(builder, ["train"], num_threads=1, deterministic=True, seed=0)
  jpegs = []
  for episode in episodes.take(16):
    jpegs.extend(step["observation"]["image_0"].numpy() for step in episode["steps"])
  frames = tf.constant([jpegs[i % len(jpegs)] for i in range(2 * batch_size)])
  decode_all = tf.function(lambda encoded: tf.map_fn(
      lambda jpeg: rlds_io.decode_and_resize(tf, jpeg, OUTPUT_SIZE), encoded,
      fn_output_signature=tf.uint8, parallel_iterations=1))
  decode_all(frames)
  repeats = 5
  start, cpu_start = time.perf_counter(), time.process_time()
  for _ in range(repeats):
    decode_all(frames).numpy()
  seconds = (time.perf_counter() - start) / repeats
  cpu_seconds = (time.process_time() - cpu_start) / repeats
  return batch_size / seconds, batch_size / cpu_seconds, float(np.mean([len(j) for j in jpegs]))


def _pipeline_rate(data_dir: str, threads: int, batch_size: int, batches: int,
                   shuffle_buffer: int) -> tuple[float, float, int, int]:
  """(transitions/s, transitions per CPU-second of the whole process, peak RSS, RSS increase)."""
  from ptr_jax.data import (EpisodeFilter, PipelineConfig, RldsTransitionSource, TaskVocabulary,
                            TransitionConfig, load_index, select_episodes)
  index = load_index(data_dir, DATASET, image_size=STORED_SIZE, num_threads=threads)
  vocab = TaskVocabulary.build(index.report.tasks)
  before = _resident_bytes()
  with _PeakMemory() as memory:
    source = RldsTransitionSource(
        index, select_episodes(index.records, EpisodeFilter()), vocab,
        TransitionConfig(image_size=OUTPUT_SIZE),
        PipelineConfig(batch_size=batch_size, shuffle_buffer=shuffle_buffer, num_threads=threads,
                       ram_budget_gb=2.0, seed=0))
    warmup = max(3, 2 * shuffle_buffer // batch_size)
    for _ in range(warmup):
      source.sample(batch_size)
    start, cpu_start = time.perf_counter(), time.process_time()
    for _ in range(batches):
      batch = source.sample(batch_size)
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
  assert batch.images.shape == (batch_size, OUTPUT_SIZE, OUTPUT_SIZE, 3)
  transitions = batches * batch_size
  return transitions / seconds, transitions / cpu_seconds, memory.peak, memory.peak - before


def main(argv):
  del argv
  builder_dir = os.path.join(_DATA_DIR.value, DATASET, "1.0.0")
  if not os.path.isdir(builder_dir):
    start = time.perf_counter()
    child = multiprocessing.get_context("spawn").Process(
        target=_generate, args=(_DATA_DIR.value, _EPISODES.value))
    child.start()
    child.join()
    if child.exitcode != 0:
      raise RuntimeError(f"dataset generation failed with exit code {child.exitcode}")
    print(f"generated {_EPISODES.value} episodes in {time.perf_counter() - start:.0f} s")
  import tensorflow as tf
  # One op thread, so the ceiling is a one-core rate (the pipeline sets its own thread pool).
  tf.config.threading.set_intra_op_parallelism_threads(1)
  tf.config.threading.set_inter_op_parallelism_threads(1)
  from ptr_jax.data import rlds_io
  rlds_io.import_tf()
  ceiling, ceiling_per_cpu, jpeg_bytes = _ceiling(tf, builder_dir, _BATCH_SIZE.value)
  results = {"cpu_cores": os.cpu_count(), "batch_size": _BATCH_SIZE.value,
             "jpeg_mean_bytes": round(jpeg_bytes),
             "ceiling_transitions_per_s_one_thread": round(ceiling, 1),
             "ceiling_transitions_per_cpu_s": round(ceiling_per_cpu, 1), "pipelines": []}
  for threads in (int(count) for count in _THREADS.value):
    rate, rate_per_cpu, peak, increase = _pipeline_rate(
        _DATA_DIR.value, threads, _BATCH_SIZE.value, _BATCHES.value, _SHUFFLE_BUFFER.value)
    results["pipelines"].append({
        "threads": threads, "transitions_per_s": round(rate, 1),
        "transitions_per_s_per_thread": round(rate / threads, 1),
        "transitions_per_cpu_s": round(rate_per_cpu, 1),
        "fraction_of_ceiling_per_cpu_s": round(rate_per_cpu / ceiling_per_cpu, 3),
        "peak_rss_gib": round(peak / 2**30, 2),
        "rss_increase_during_pipeline_gib": round(increase / 2**30, 2)})
  print(json.dumps(results, indent=2))


if __name__ == "__main__":
  app.run(main)
