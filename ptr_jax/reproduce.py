"""Reproduce a results table: every method x seed through pre-training, fine-tuning, checkpoint
selection and simulated evaluation, then one markdown report with a bar chart and the training
curves.

    rows = reproduce.run_table(table_config, workdir)   # table_config: ptr_sim.py:table

Layout: <workdir>/<method>/seed_<seed>/ is one experiment workdir (pretrain/, finetune/, with
selection.json and eval.json inside); <workdir>/report.md and report.png aggregate them. A
finished method-seed (its run.json exists) is not run again, and an interrupted one resumes from
its checkpoints, so re-running the command completes the table. <workdir>/training.png plots
each method's training curves (`report_plots.CURVE_METRICS`) over both phases, and
<workdir>/rollouts.png frames of each method's first evaluation episode. AW-BC seeds use the PTR
run of the same seed as their frozen critic, so PTR runs first. With table_config.vmap_seeds a
method's seeds train together as one seed-vmapped update (`run_method_seeds`).

The report's rows and columns are `report.aggregate` and `report.write_report`'s; its figures
are `report_plots`'.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from typing import Sequence

import jax

from ptr_jax import evaluation, report, report_plots, selection, train
from ptr_jax.workdirs import phase_workdir, seed_workdir

RUN_FILE = "run.json"


def run_method_seed(config, workdir: str, *, progress: bool = True) -> dict:
  """pretrain -> finetune (if the method has one) -> select -> evaluate in `workdir`; returns
  the eval record plus wall_seconds, also written to <workdir>/run.json."""
  return run_method_seeds([config], [workdir], progress=progress)[0]


def run_method_seeds(configs: Sequence, workdirs: Sequence[str], *,
                     progress: bool = True) -> list[dict]:
  """`run_method_seed` for several seeds of one method, trained together (one seed-vmapped
  update, `train.run_seeds`), then selected and evaluated one by one. Seeds whose run.json
  exists are read, not run; a seed whose config asks for eval.every_checkpoint has its other
  scored checkpoints evaluated after every seed's run.json is written (on a later call too,
  without training, if its record lacks them) and its run.json updated, so the
  selection-vs-success measurement can follow a table on the same checkpoints. A seed's
  wall_seconds is its share of the joint training time (`train.TrainResult.train_seconds`, over
  every invocation that resumed its phases, as their checkpoints record it) plus its own
  selection and evaluation (not counting such a later evaluation); seeds_trained_together is
  the most seeds that any of those invocations trained together."""
  paths = [os.path.join(workdir, RUN_FILE) for workdir in workdirs]
  todo = [index for index, path in enumerate(paths) if not os.path.exists(path)]
  if todo:
    todo_configs, todo_dirs = [configs[i] for i in todo], [workdirs[i] for i in todo]
    phases = ["pretrain"] + (["finetune"] if todo_configs[0].finetune.enabled else [])
    results = [train.run_seeds(todo_configs, todo_dirs, phase, progress=progress)
               for phase in phases]
    for slot, index in enumerate(todo):
      config, start = configs[index], time.perf_counter()
      selection.run(config, workdirs[index], progress=progress)
      # The selected checkpoint first, its run.json written before any every-checkpoint
      # evaluation (below): a call cut off during that curve keeps the seed's result.
      record = evaluation.run(config, workdirs[index], progress=progress, every_checkpoint=False)
      runs = [phase_results[slot] for phase_results in results]
      record["wall_seconds"] = (sum(run.train_seconds for run in runs)
                                + time.perf_counter() - start)
      record["seeds_trained_together"] = max(run.seeds_trained_together for run in runs)
      record["device"] = jax.devices()[0].device_kind
      record["date"] = report.utc_today()
      record["train_steps"] = {
          "pretrain": config.pretrain.num_steps,
          "finetune": config.finetune.num_steps if config.finetune.enabled else 0}
      with open(paths[index], "w", encoding="utf-8") as file:
        json.dump(record, file, indent=1)
  records = []
  for config, workdir, path in zip(configs, workdirs, paths):
    with open(path, encoding="utf-8") as file:
      record = json.load(file)
    if config.eval.every_checkpoint and "selection_vs_success" not in record:
      record["selection_vs_success"] = evaluation.add_selection_vs_success(
          config, workdir, progress=progress)
      with open(path, "w", encoding="utf-8") as file:
        json.dump(record, file, indent=1)
    records.append(record)
  return records


def method_names(methods) -> list[str]:
  """Method names from a tuple of names or from the command line's spellings, which reach the
  config as a string or a 1-tuple: ptr,bc_finetune | (ptr,bc_finetune) | ('ptr', 'bc_finetune')."""
  entries = [methods] if isinstance(methods, str) else list(methods)
  names = []
  for entry in entries:
    names += [name.strip(" '\"()[]") for name in entry.split(",")]
  return [name for name in names if name]


def _ordered_methods(methods: Sequence[str]) -> list[str]:
  """PTR first: AW-BC reads the PTR run of its seed."""
  return sorted(methods, key=lambda method: method != "ptr")


def _table_methods(table_config) -> list[str]:
  methods = _ordered_methods(method_names(table_config.methods) or list(table_config.runs.keys()))
  unknown = set(methods) - set(table_config.runs.keys())
  if unknown:
    raise ValueError(f"table_config.methods names unknown methods {sorted(unknown)}; known: "
                     f"{sorted(table_config.runs.keys())}")
  return methods

def _report(table_config, workdir: str, records: Sequence[dict],
            missing: Sequence[str] = ()) -> list[dict]:
  rows = report.aggregate(records)
  curves = report_plots.plot_training_curves(workdir, records)
  selection_plot = report_plots.plot_selection_vs_success(workdir, records)
  learning = report_plots.learning_curves(records)
  learning_plot = report_plots.plot_learning_curves(workdir, learning)
  rollouts = report_plots.plot_rollouts(workdir, records)
  from envs import suites  # pylint: disable=import-outside-toplevel
  report.write_report(rows, workdir, title=f"PTR simulated table: {table_config.suite}",
               setting=table_config.get("setting", ""),
               full_steps=table_config.get("full_steps"), paper=dict(table_config.paper),
               target_tasks=suites.get_suite(table_config.suite).target_tasks, missing=missing,
               curves_file=curves and os.path.basename(curves),
               selection_file=selection_plot and os.path.basename(selection_plot),
               learning=learning,
               learning_file=learning_plot and os.path.basename(learning_plot),
               rollouts_file=rollouts and os.path.basename(rollouts))
  return rows


def seed_config(table_config, workdir: str, method: str, seed: int):
  """The experiment config of one method-seed of the table. AW-BC without an awbc_workdir of its
  own weights with the table's PTR run of the same seed, so its frozen networks are the table's
  PTR agent, with any `--config.runs.ptr.agent...` overrides."""
  config = table_config.runs[method].copy_and_resolve_references()
  config.seed = seed
  if config.agent.kind == "bc" and config.agent.awbc.enabled and not config.awbc_workdir:
    config.awbc_workdir = phase_workdir(seed_workdir(workdir, "ptr", seed), "finetune")
    config.agent.awbc.agent = table_config.runs.ptr.agent.copy_and_resolve_references()
  return config


def run_table(table_config, workdir: str, *, progress: bool = True) -> list[dict]:
  """Runs table_config.methods (empty: every entry of table_config.runs) for every seed of
  table_config.seeds, writes the report and returns its rows. table_config.vmap_seeds trains a
  method's seeds together (`run_method_seeds`), one seed after the other otherwise."""
  records = []
  for method in _table_methods(table_config):
    configs = [seed_config(table_config, workdir, method, seed) for seed in table_config.seeds]
    run_dirs = [seed_workdir(workdir, method, seed) for seed in table_config.seeds]
    if table_config.get("vmap_seeds"):
      records += run_method_seeds(configs, run_dirs, progress=progress)
    else:
      records += [run_method_seed(config, run_dir, progress=progress)
                  for config, run_dir in zip(configs, run_dirs)]
  return _report(table_config, workdir, records)


def report_table(table_config, workdir: str) -> tuple[list[dict], list[str]]:
  """The report of the method-seeds that have finished (their run.json exists), training
  nothing: for a table assembled from runs made elsewhere (one GPU command per method, say).
  Returns (rows, the "<method>/seed_<seed>" runs still missing)."""
  records, missing = [], []
  for method in _table_methods(table_config):
    for seed in table_config.seeds:
      path = os.path.join(seed_workdir(workdir, method, seed), RUN_FILE)
      if not os.path.exists(path):
        missing.append(f"{method}/seed_{seed}")
        continue
      with open(path, encoding="utf-8") as file:
        records.append(json.load(file))
  if not records:
    raise FileNotFoundError(f"no finished method-seed ({RUN_FILE}) under {workdir}")
  return _report(table_config, workdir, records, missing), missing


def generate_suite_data(suite: str, data_dir: str, *, size: str, image_size: int | None = None,
                        seed: int = 0, heldout_seed: int = 1, workers: int = 1) -> None:
  """Writes what the sim configs read: <data_dir>/<prior>.npz and <target>.npz (seed) and
  <data_dir>/heldout/<target>.npz (heldout_seed), as launch.generate_data --format=npz names
  them, frames rendered at image_size (None: the scene's default); files that exist are kept."""
  from envs import generation, scene, suites  # pylint: disable=import-outside-toplevel
  image_size = image_size or scene.DEFAULT_IMAGE_SIZE
  suite_spec = suites.get_suite(suite)
  outputs = ((suite_spec.prior, data_dir, seed), (suite_spec.target, data_dir, seed),
             (suite_spec.target, os.path.join(data_dir, "heldout"), heldout_seed))
  for spec, directory, dataset_seed in outputs:
    name = spec.name if size == "full" else f"{spec.name}_{size}"
    path = os.path.join(directory, f"{name}.npz")
    if os.path.exists(path):
      continue
    episodes, _ = generation.generate(generation.dataset_jobs(spec, size), seed=dataset_seed,
                                      image_size=image_size, workers=workers, description=name)
    generation.save_episodes(path, episodes)


def quickstart(table_config, workdir: str) -> str:
  """`make quickstart`: generate the smoke-sized suite data under <workdir>/data (it sets
  table_config.data_dir, which every run shares), run the table (PTR and BC finetune at the
  quickstart scale), and add PTR's Q-vs-time plot, its actions against a held-out demo's and a
  rollout GIF to <workdir>/report.md.
  Returns the report path."""
  table_config.data_dir = os.path.join(workdir, "data")
  generate_suite_data(table_config.suite, table_config.data_dir, size="smoke")
  run_table(table_config, workdir)
  ptr_finetune = phase_workdir(os.path.join(workdir, "ptr", "seed_0"), "finetune")
  extras = ["## PTR, seed 0", ""]
  q_plot = os.path.join(ptr_finetune, selection.PLOT_FILE)
  if os.path.exists(q_plot):
    shutil.copy(q_plot, os.path.join(workdir, "ptr_q_curves.png"))
    extras += ["Q over the held-out target demonstrations for each fine-tuning checkpoint:", "",
               "![PTR Q vs time](ptr_q_curves.png)", ""]
  actions_plot = os.path.join(ptr_finetune, selection.ACTIONS_PLOT_FILE)
  if os.path.exists(actions_plot):
    shutil.copy(actions_plot, os.path.join(workdir, "ptr_actions.png"))
    extras += ["The selected checkpoint's actions against a held-out demonstration's:", "",
               "![PTR actions](ptr_actions.png)", ""]
  with open(os.path.join(ptr_finetune, evaluation.EVAL_FILE), encoding="utf-8") as file:
    videos = [video for task in json.load(file)["tasks"] for video in task["video_paths"]]
  if videos:
    shutil.copy(videos[0], os.path.join(workdir, "ptr_rollout.gif"))
    extras += ["A rollout of the selected PTR checkpoint:", "", "![PTR rollout](ptr_rollout.gif)",
               ""]
  report_path = os.path.join(workdir, report.REPORT_FILE)
  with open(report_path, "a", encoding="utf-8") as file:
    file.write("\n".join(["", *extras]))
  return report_path
