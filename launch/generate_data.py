r"""Generates a simulation suite's pre-training and target datasets with the scripted demonstrators.

  python -m launch.generate_data --suite=bin_sort --size=full --out_dir=/data/sim \
      --format=rlds --workers=8 --seed=0

--format=rlds writes the bridge RLDS layout (needs TensorFlow) as <out_dir>/<dataset>/1.0.0, with
frames rendered at --image_size and stored at --stored_image_size (256, as bridge);
--format=npz writes <out_dir>/<dataset>.npz for `envs.load_episodes` (TF-free, for GPU machines).
Every episode's file_path names the scene version (collection "ptr_sim_v4"), and an npz file
stores it too. --noise is the demonstrator's action noise (the paper's 0.1 by default);
--keep_failures also keeps the failed attempts (npz only), labelled with their outcome and
sparse reward (`envs.generation.load_outcomes`). Output is deterministic given --seed (and
independent of --workers). Prints one JSON line per dataset with its counts and the generation
rate.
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
flags.DEFINE_integer("image_size", 0, "Rendered image size (square), as policies see it "
                     "(envs.scene.IMAGE_SIZES); 0: the scene's default, 128.")
flags.DEFINE_integer("stored_image_size", 256,
                     "rlds only: frames are resampled to this size (bridge stores 256x256).")
flags.DEFINE_list("datasets", ["prior", "target"], "Which of the suite's datasets to write.")
flags.DEFINE_bool("overwrite", False, "Replace existing datasets.")
flags.DEFINE_float("noise", 0.1, "Std of the demonstrator's Gaussian noise on every dimension of "
                   "the normalised action (the paper's collection: 0.1).")
flags.DEFINE_bool("keep_failures", False, "Also keep the failed attempts (npz only), each "
                  "labelled with its outcome and per-step sparse reward.")


def main(argv):
  del argv
  # After absl parsed the flags: importing envs sets MUJOCO_GL.
  from envs import demonstrator, generation, scene, suites

  suite = suites.get_suite(FLAGS.suite)
  image_size = scene.check_image_size(FLAGS.image_size or scene.DEFAULT_IMAGE_SIZE)
  if FLAGS.keep_failures and FLAGS.format == "rlds":
    raise app.UsageError("--keep_failures needs --format=npz: the RLDS layout has no per-episode "
                         "outcome, and a failed attempt would read as a demonstration")
  if FLAGS.noise < 0:
    raise app.UsageError(f"--noise must be >= 0, got {FLAGS.noise}")
  demo_config = demonstrator.DemoConfig(noise=FLAGS.noise)
  specs = {"prior": suite.prior, "target": suite.target}
  unknown = set(FLAGS.datasets) - set(specs)
  if unknown:
    raise app.UsageError(f"--datasets must name prior and/or target, got {sorted(unknown)}")
  for which in FLAGS.datasets:
    spec = specs[which]
    jobs = generation.dataset_jobs(spec, FLAGS.size)
    name = spec.name if FLAGS.size == "full" else f"{spec.name}_smoke"
    episodes, stats = generation.generate(
        jobs, seed=FLAGS.seed, image_size=image_size, workers=FLAGS.workers,
        description=name, demo_config=demo_config, keep_failures=FLAGS.keep_failures)
    if FLAGS.format == "rlds":
      from ptr_jax.data import write_rlds_dataset
      path = write_rlds_dataset(episodes, FLAGS.out_dir, name, image_size=FLAGS.stored_image_size,
                                overwrite=FLAGS.overwrite)
    else:
      path = os.path.join(FLAGS.out_dir, f"{name}.npz")
      if os.path.exists(path) and not FLAGS.overwrite:
        raise FileExistsError(f"{path} exists (pass --overwrite)")
      generation.save_episodes(path, episodes, stats.outcomes)
    print(json.dumps({
        "suite": suite.name, "dataset": name, "role": which, "path": path,
        "scene_version": scene.SCENE_VERSION, "noise": FLAGS.noise,
        "episodes": stats.episodes, "failures_kept": stats.failures, "steps": stats.steps,
        "attempts": stats.attempts,
        "grasp_retries": stats.retries, "seconds": round(stats.seconds, 2),
        "workers": stats.workers,
        "episodes_per_second_per_core": round(stats.episodes_per_second_per_core, 3)}))


if __name__ == "__main__":
  app.run(main)
