"""Cost of building the per-episode metadata index, per episode, after TensorFlow's start-up.

    python -m benchmarks.index --data_dir=/tmp/ptr_loader_bench --dataset=bench_bridge

(`python -m benchmarks.loader` generates that dataset.) The index is rebuilt into a temporary
file, so the dataset's own cache is left alone.
"""

import tempfile
import time

from absl import app, flags

from ptr_jax import data

_DATA_DIR = flags.DEFINE_string("data_dir", None, "Directory holding the dataset.", required=True)
_DATASET = flags.DEFINE_string("dataset", None, "Dataset name.", required=True)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  with tempfile.TemporaryDirectory() as scratch:
    index_path = f"{scratch}/index.json"
    build = lambda threads: data.load_index(_DATA_DIR.value, _DATASET.value, rebuild=True,
                                            index_path=index_path, num_threads=threads)
    build(2)  # TensorFlow's start-up stays out of the numbers
    for threads in (1, 2):
      start, cpu_start = time.perf_counter(), time.process_time()
      episodes = len(build(threads).records)
      wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
      print(f"threads={threads}: {episodes} episodes, {1e3 * wall / episodes:.1f} ms wall and "
            f"{1e3 * cpu / episodes:.1f} ms CPU per episode")


if __name__ == "__main__":
  app.run(main)
