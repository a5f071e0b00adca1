r"""Generates a simulation suite's pre-training and target datasets with the scripted demonstrators.

  python -m launch.generate_data --suite=bin_sort --size=full --out_dir=/data/sim \
      --format=rlds --workers=8 --seed=0

--format=rlds writes the bridge RLDS layout (needs TensorFlow) as <out_dir>/<dataset>/1.0.0, with
frames rendered at --image_size and stored at --stored_image_size (256, as bridge);
--format=npz writes <out_dir>/<dataset>.npz for `envs.load_episodes` (TF-free, for GPU machines).
Output is deterministic given --seed (and independent of --workers). Prints one JSON line per
dataset with its counts and the generation rate.
"""

from __future__ import annotations

import json
import os

from absl import app, flags

FLAGS = flags.FLAGS
flags.DEFINE_string("suite", None, "Suite name (envs.suites.SUITES).", required=True)
flags.DEFINE_enum("size", "smoke", ["smoke", "full"], "Dataset size.")
flags.DEFINE_string("out_dir", None, "Output directory.", required=True)
flags.DEFINE_enum("format", "npz", ["rlds", "npz"], "rlds (bridge layout, TF) or npz (TF-free).")
flags.DEFINE_integer("seed", 0, "Generation seed.")
flags.DEFINE_integer("workers", 1, "Worker processes.")
flags.DEFINE_integer("image_size", 64, "Rendered image size (square), as policies see it.")
flags.DEFINE_integer("stored_image_size", 256,
                     "rlds only: frames are resampled to this size (bridge stores 256x256).")
flags.DEFINE_list("datasets", ["prior", "target"], "Which of the suite's datasets to write.")
flags.DEFINE_bool("overwrite", False, "Replace existing datasets.")


def main(argv):
  del argv
  from envs import generation, suites  # after absl parsed flags: importing envs sets MUJOCO_GL

  suite = suites.get_suite(FLAGS.suite)
  specs = {"prior": suite.prior, "target": suite.target}
  unknown = set(FLAGS.datasets) - set(specs)
  if unknown:
    raise app.UsageError(f"--datasets must name prior and/or target, got {sorted(unknown)}")
  for which in FLAGS.datasets:
    spec = specs[which]
    jobs = generation.dataset_jobs(spec, FLAGS.size)
    name = spec.name if FLAGS.size == "full" else f"{spec.name}_smoke"
    episodes, stats = generation.generate(jobs, seed=FLAGS.seed, image_size=FLAGS.image_size,
                                          workers=FLAGS.workers, description=name)
    if FLAGS.format == "rlds":
      from ptr_jax.data import write_rlds_dataset
      path = write_rlds_dataset(episodes, FLAGS.out_dir, name, image_size=FLAGS.stored_image_size,
                                overwrite=FLAGS.overwrite)
    else:
      path = os.path.join(FLAGS.out_dir, f"{name}.npz")
      if os.path.exists(path) and not FLAGS.overwrite:
        raise FileExistsError(f"{path} exists (pass --overwrite)")
      generation.save_episodes(path, episodes)
    print(json.dumps({
        "suite": suite.name, "dataset": name, "role": which, "path": path,
        "episodes": stats.episodes, "steps": stats.steps, "attempts": stats.attempts,
        "grasp_retries": stats.retries, "seconds": round(stats.seconds, 2),
        "workers": stats.workers,
        "episodes_per_second_per_core": round(stats.episodes_per_second_per_core, 3)}))


if __name__ == "__main__":
  app.run(main)
