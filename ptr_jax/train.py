"""The PTR training loop: pre-training, fine-tuning and every baseline, resumable from its workdir.

    data = training_data.TrainData.from_datasets(prior_dataset, target_dataset, seed=config.seed)
    writer = metrics_writer.make_writer(workdir)
    result = train.train(config, workdir, data=data, phase="pretrain", writer=writer)
    result = train.train(config, finetune_workdir, data=data, phase="finetune", writer=writer,
                         init_workdir=workdir)
    result = train.run(config, workdir, "pretrain")  # the data and writer the config names

`config` is an experiment config (`experiments/configs/`): `seed`, `agent` (an agent config,
`ptr_jax.agents.configs`), `data` (`training_data.experiment_data`) and one sub-dict per phase,
`pretrain` and `finetune`, each with
  num_steps         updates in this phase
  batch_size        transitions per update (the global batch on several devices or hosts)
  tau               prior fraction of every batch: 1 = prior only (pre-training, zero-shot),
                    0 < tau < 1 = floor(B * tau) prior rows + the rest target rows (fine-tuning,
                    joint training), 0 = target only
  log_every         steps between metric writes (the only steps that copy metrics to the host)
  checkpoint_every  steps between checkpoints (the last step is always saved)
  max_to_keep       checkpoints kept (0 keeps all; fine-tuning keeps all for selection)

Phases. "pretrain" starts from fresh parameters (seeded by config.seed). "finetune" continues
the very same AgentState (parameters, targets, optimiser moments, rng, step counter) from the
latest checkpoint of `init_workdir`, after `compatibility.check_compatible` accepted the agent
config, task vocabulary, action bounds and image size. Joint training (COG, BC joint) and
target-only training are "pretrain" with tau < 1.

Resuming. If `workdir` holds a checkpoint, the run continues from the latest one: state, data
sampler positions and step; the same command therefore ends, on CPU with a fixed seed, with the
parameters of an uninterrupted run. The resumed config's seed, agent and this phase's entry must
match the checkpoint's, except for the loop lengths and logging (`resume.RESUMABLE_KEYS`); the
data are checked by their fingerprint, and the other entries (data paths, eval, mesh, log) may
change.

The loop. Each phase config may also set updates_per_dispatch (K, default 1; it must divide
log_every and checkpoint_every): K updates run per jitted call (`dispatch.compiled_dispatch`, a
lax.scan), with every batch drawn by the run's BatchMixer and its rows gathered on the
accelerator from device-resident data (config.data.placement "device", the default for in-memory
data) or on the host ("host": the streamed prior). Both give the same batches. Checkpoints are
written in a background thread from a copy of the state (one host; `checkpoint_writer`), and
SIGTERM stops the loop after its current dispatch with an interim checkpoint of the step it
reached (`checkpoint_writer.Terminated`), so a killed and re-run command loses no step.

Non-finite values. Every step records, on device, the first step at which each metric became
NaN or Inf; log and checkpoint steps check the record, so a broken run raises
`NonFiniteMetricsError` naming the metric and the step, before it could save a broken state.

Devices. `config.mesh` (`parallel.mesh_from_config`; absent or num_devices 1 on one host: one
device) replicates the state over a 1-D "data" mesh and splits every batch's rows over it; the
step computes what one device computes on the same global batch (to float rounding), and
checkpoints hold the state whole, so a run resumes under any device count. On several hosts each
host draws its part of every global batch from its share of the data (`host_shares`), and every
checkpoint holds every host's sampler positions.

Seeds. `train_seeds` (and `run_seeds`) train several runs that differ only in config.seed as
one update vmapped over the seeds, each with its own workdir, samplers, checkpoints and writer;
they match separate `train` runs to float rounding and resume exactly. A phase's seed_batching
"unroll" (default "vmap") writes the update out once per seed instead (`dispatch.over_seeds`:
dense convolutions where vmap makes grouped ones), the same update to float rounding.
"""


from __future__ import annotations

import dataclasses
import logging
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import ml_collections
import tqdm

from ptr_jax import (checkpoint_writer, checkpoints, compatibility, dispatch, host_shares,
                     metrics_writer, parallel, resume, workdir_lock)
from ptr_jax.agents.common import AgentState, stack_trees
from ptr_jax.data.mixing import BatchMixer, MixingSchedule
from ptr_jax.metrics_writer import MetricsWriter
from ptr_jax.training_data import TrainData, experiment_data, frozen_awbc_agent
from ptr_jax.workdirs import phase_workdir

PHASES = ("pretrain", "finetune")


class NonFiniteMetricsError(FloatingPointError):
  """A metric became NaN or Inf; the message names it, its first step and the kept checkpoint."""


@dataclasses.dataclass
class TrainResult:
  """state: the final AgentState; step: its step; metrics: the last logged metrics (host
  floats); workdir: where the checkpoints are; train_seconds: this run's share of the phase's
  wall time so far, over every invocation that resumed it (each adds its time up to its last
  checkpoint, divided by the number of runs it trained together as seeds);
  seeds_trained_together: the most runs any of those invocations trained together."""

  state: AgentState
  step: int
  metrics: dict[str, float]
  workdir: str
  train_seconds: float = 0.0
  seeds_trained_together: int = 1


def _raise_if_nonfinite(first_bad_step: dict, workdir: str,
                        saver: checkpoint_writer.Writer) -> None:
  bad = {name: int(step) for name, step in jax.device_get(first_bad_step).items() if step >= 0}
  if not bad:
    return
  saver.wait()  # the checkpoint being written (of an earlier, finite step) is the last good one
  ordered = sorted(bad, key=lambda name: (bad[name], "loss" not in name, name))
  kept = checkpoints.latest_step(workdir)
  message = (f"training stopped: train/{ordered[0]} became non-finite (NaN or Inf) at step "
             f"{bad[ordered[0]]}")
  if len(ordered) > 1:
    message += "; also non-finite: " + ", ".join(f"train/{name} (step {bad[name]})"
                                                for name in ordered[1:])
  message += (f". The last good checkpoint is step {kept} in {checkpoints.checkpoint_dir(workdir)}"
              if kept is not None else ". No checkpoint was saved before that")
  raise NonFiniteMetricsError(message)


def _schedule(phase_config, init_step: int) -> MixingSchedule:
  if init_step:  # fine-tuning continues the step counter of pre-training
    return MixingSchedule.finetuning(tau=phase_config.tau, start_step=init_step)
  return MixingSchedule(tau=phase_config.tau)


@dataclasses.dataclass
class SeedRun:
  """One run of `train_seeds`: the arguments `train` takes for one workdir."""

  config: ml_collections.ConfigDict
  workdir: str
  data: TrainData
  writer: MetricsWriter | None = None
  init_workdir: str | None = None
  frozen_agent: AgentState | None = None


def train(config, workdir: str, *, data: TrainData, phase: str = "pretrain",
          writer: MetricsWriter | None = None, init_workdir: str | None = None,
          frozen_agent: AgentState | None = None, progress: bool = True) -> TrainResult:
  """Runs (or resumes) one phase in `workdir`; returns the final state.

  data: the samplers; phase: "pretrain" or "finetune" (see the module docstring);
  writer: receives train/, data/ and timer/ metrics every `log_every` steps (None: not logged);
  init_workdir: the run fine-tuning continues (phase "finetune" only);
  frozen_agent: the fine-tuned PTR state whose critic weights AW-BC (config.agent.awbc).
  config.mesh (optional) selects the devices (see the module docstring); on several hosts `data`
  is this host's share and batch_size stays the global batch size.
  Raises NonFiniteMetricsError on NaN/Inf metrics and ValueError on an incompatible checkpoint
  or a batch size that the device count does not divide.
  """
  run = SeedRun(config, workdir, data, writer, init_workdir, frozen_agent)
  return train_seeds([run], phase=phase, progress=progress)[0]


def _check_seed_runs(runs: Sequence[SeedRun], phase: str) -> None:
  """Seed-vmapped runs must be one experiment but for config.seed, on one device."""
  reference = runs[0].config
  for run in runs[1:]:
    for key in ("agent", phase):
      if run.config[key].to_json_best_effort(sort_keys=True) != reference[key].to_json_best_effort(
          sort_keys=True):
        raise ValueError(f"train_seeds: the runs differ in config.{key}; only config.seed may "
                         f"differ ({run.workdir} vs {runs[0].workdir})")
  if len({run.config.seed for run in runs}) != len(runs):
    raise ValueError(f"train_seeds: two runs share a seed: {[run.config.seed for run in runs]}")
  if parallel.mesh_from_config(reference.get("mesh")) is not None:
    raise ValueError("train_seeds: several seeds run on one device; set config.mesh.num_devices=1")


@workdir_lock.holding(lambda runs, **_: [run.workdir for run in runs])
def train_seeds(runs: Sequence[SeedRun], *, phase: str = "pretrain",
                progress: bool = True) -> list[TrainResult]:
  """`train` for several runs that differ only in config.seed (and so in parameters and data
  draws), as one jitted update vmapped over the seeds: many small kernels become fewer larger
  ones on an accelerator. Each run keeps its own workdir, samplers, checkpoints (one seed's
  state each, as `train` writes them) and writer, and resumes like `train`, from the newest step
  that every run holds (`resume.align_seed_runs`: a kill during one step's writes leaves some
  seeds a step ahead). A non-finite metric in any seed stops all of them
  (NonFiniteMetricsError, the last good checkpoints kept). One run is exactly `train`. Returns
  one TrainResult per run, in order.
  """
  if phase not in PHASES:
    raise ValueError(f"unknown phase {phase!r}; expected one of {PHASES}")
  if not runs:
    raise ValueError("train_seeds needs at least one run")
  vmapped = len(runs) > 1
  if vmapped:
    _check_seed_runs(runs, phase)
  for run in runs:  # bad step counts and sizes, an unfinished pre-training: before any work
    resume.preflight(run.config, run.workdir, phase, run.init_workdir)
  if vmapped:
    resume.align_seed_runs([run.workdir for run in runs])
  config = runs[0].config
  phase_config = config[phase]
  mesh = parallel.mesh_from_config(config.get("mesh"))
  if mesh is not None and phase_config.batch_size % mesh.size:
    raise ValueError(f"config.{phase}.batch_size={phase_config.batch_size} is not divisible by "
                     f"the {mesh.size} devices of config.mesh (num_devices="
                     f"{config.mesh.get('num_devices', 1)}); use a multiple of {mesh.size}")

  def mixer_factory(data: TrainData):
    def make(init_step: int) -> BatchMixer:
      schedule = _schedule(phase_config, init_step)
      if jax.process_count() > 1:  # this host's rows of each global batch
        return host_shares.host_mixer(data.prior, data.target, schedule, phase_config.batch_size,
                                   data.vocab)
      return BatchMixer(data.prior, data.target, schedule, phase_config.batch_size, data.vocab)
    return make

  clock_start = time.perf_counter()
  states, mixers, inits, timings = zip(*[
      resume.initial_state(run.config, run.workdir, phase, run.data, mixer_factory(run.data),
                           run.init_workdir, run.frozen_agent, mesh) for run in runs])

  def train_seconds(index: int) -> float:  # run index's share, earlier invocations included
    return timings[index]["train_seconds"] + (time.perf_counter() - clock_start) / len(runs)

  def together(index: int) -> int:  # this invocation counts only if it trains
    return max(timings[index]["seeds_trained_together"],
               len(runs) if start_step < end_step else 1)

  start_steps = {int(jax.device_get(state.step)) for state in states}
  if len(start_steps) > 1:
    raise ValueError(f"train_seeds: the runs are at different steps {sorted(start_steps)}; "
                     "resume them one by one with train() first")
  start_step = start_steps.pop()
  end_step = (inits[0]["step"] if inits[0] else 0) + phase_config.num_steps
  placement = dispatch.choose_placement(config.get("data"), mixers,
                                         [run.data.fingerprint for run in runs], mesh)
  metadata = [resume.checkpoint_metadata(run.config, phase, run.data, init)
              for run, init in zip(runs, inits)]
  vocab_size = runs[0].data.vocab.size
  names = dispatch.metric_names(config.agent, states[0], checkpoints.example_batch(
      config.agent, vocab_size=vocab_size, image_size=runs[0].data.transitions.image_size))
  state = stack_trees(states) if vmapped else states[0]
  del states  # donated to the first dispatch
  step_fn = dispatch.compiled_dispatch(config.agent, placement=placement, num_tasks=vocab_size,
                                       num_seeds=len(runs) if vmapped else 0, mesh=mesh,
                                       state=state,
                                       seed_batching=phase_config.get("seed_batching", "vmap"))
  device_rows, offsets = None, None
  if placement == "device" and start_step < end_step:
    mixer = mixers[0]
    device_rows, offsets = dispatch.build_device_rows(
        mixer.prior.dataset if mixer.prior is not None else None,
        mixer.target.dataset if mixer.target is not None else None, mesh)
  first_bad_step = dispatch.first_bad_record(names, mesh)
  per_dispatch = phase_config.get("updates_per_dispatch", 1)  # checked by resume.preflight
  saver = checkpoint_writer.Writer(asynchronous=jax.process_count() == 1,
                                   max_to_keep=phase_config.max_to_keep or None)
  last_metrics: list[dict[str, float]] = [{} for _ in runs]
  interval_start, interval_steps, data_seconds = time.perf_counter(), 0, 0.0
  bar = tqdm.tqdm(total=end_step, initial=start_step, desc=phase, disable=not progress,
                  dynamic_ncols=True)
  step = start_step  # = state.step
  with checkpoint_writer.StopRequest() as stop_request:
    try:
      while step < end_step:
        # Up to the next multiple of updates_per_dispatch, which divides the log and checkpoint
        # intervals, so every log and checkpoint step ends a dispatch.
        stop = min(end_step, (step // per_dispatch + 1) * per_dispatch)
        data_start = time.perf_counter()
        draws = dispatch.draw(mixers, stop - step, placement=placement, offsets=offsets,
                              vmapped=vmapped, mesh=mesh)
        data_seconds += time.perf_counter() - data_start
        with jax.transfer_guard("disallow"):  # no hidden host<->device copies in the hot loop
          state, first_bad_step, metrics = step_fn(state, first_bad_step, device_rows,
                                                   draws.rows_or_batches)
        interval_steps += stop - step
        bar.update(stop - step)
        step = stop
        log_now = step % phase_config.log_every == 0 or step == end_step
        regular_save = step % phase_config.checkpoint_every == 0 or step == end_step
        stopping = stop_request.requested and step < end_step
        save_now = regular_save or stopping
        if log_now or save_now:
          _raise_if_nonfinite(first_bad_step, runs[0].workdir, saver)
        if log_now:
          host_metrics = jax.device_get(metrics)
          elapsed = time.perf_counter() - interval_start  # after the sync: device time included
          timers = {"timer/steps_per_second": interval_steps / elapsed,
                    "timer/data_seconds_per_step": data_seconds / interval_steps,
                    "timer/data_fraction": data_seconds / elapsed}
          for index, run in enumerate(runs):
            values = {f"train/{name}": float(value[index] if vmapped else value)
                      for name, value in host_metrics.items()}
            values.update(draws.data_metrics[index])
            values.update(timers)
            last_metrics[index] = values
            if run.writer is not None:
              run.writer.write(step, values)
          bar.set_postfix({name.split("/")[-1]: f"{value:.3g}"
                           for name, value in last_metrics[0].items()
                           if name in ("train/critic_loss", "train/bc_loss", "train/q_data")})
          interval_start, interval_steps, data_seconds = time.perf_counter(), 0, 0.0
        if save_now:
          # Everything the write needs is taken now; the write itself overlaps the next updates.
          run_states = checkpoint_writer.run_states(state, len(runs), vmapped=vmapped,
                                                    copy=saver.asynchronous)
          saver.submit([dict(workdir=run.workdir, step=step, state=run_states[index],
                             metadata={**metadata[index], "train_seconds": train_seconds(index),
                                       "seeds_trained_together": together(index)},
                             data_state=host_shares.checkpoint_data_state(
                                 mixers[index].get_state()))
                        for index, run in enumerate(runs)], interim=not regular_save)
        if stopping:
          saver.close()
          raise checkpoint_writer.Terminated(
              f"stopped by SIGTERM at step {step} of {end_step}: an interim checkpoint of step "
              f"{step} is in {', '.join(checkpoints.checkpoint_dir(run.workdir) for run in runs)}; "
              "re-run the same command to resume from it")
    except BaseException:
      saver.close(reraise=False)  # keep what was being written; the error that stopped us wins
      raise
    else:
      saver.close()
    finally:
      bar.close()
  run_states = checkpoint_writer.run_states(state, len(runs), vmapped=vmapped, copy=False)
  return [TrainResult(state=run_states[index],
                      step=max(start_step, end_step), metrics=last_metrics[index],
                      workdir=run.workdir, train_seconds=train_seconds(index),
                      seeds_trained_together=together(index))
          for index, run in enumerate(runs)]


def run(config, workdir: str, phase: str, *, writer: MetricsWriter | None = None,
        progress: bool = True) -> TrainResult:
  """What `launch.pretrain` / `launch.finetune` call: load the data the config names, build the
  writer (JSONL + TensorBoard, wandb if config.log.wandb_project), train the phase in
  <workdir>/<phase> (fine-tuning continues <workdir>/pretrain unless
  config.finetune.init_workdir names another run)."""
  return run_seeds([config], [workdir], phase, writers=[writer], progress=progress)[0]


@workdir_lock.holding(lambda configs, workdirs, phase, **_: [phase_workdir(workdir, phase)
                                                            for workdir in workdirs])
def run_seeds(configs: Sequence, workdirs: Sequence[str], phase: str, *,
              writers: Sequence[MetricsWriter | None] | None = None,
              progress: bool = True) -> list[TrainResult]:
  """`run` for several seeds of one experiment (configs differing only in seed, one workdir
  each), trained together by `train_seeds` (one seed-vmapped update). The datasets are read
  once; each seed draws from samplers of its own."""
  writers = list(writers) if writers is not None else [None] * len(configs)
  runs, own_writers, loaded = [], [], {}
  for config, workdir, writer in zip(configs, workdirs, writers):
    if phase == "finetune" and not config.finetune.enabled:
      raise ValueError(f"method {config.get('method')!r} has no fine-tuning phase "
                       "(config.finetune.enabled is False)")
    tau = config[phase].tau
    for role, needed in (("prior", tau > 0), ("target", tau < 1)):
      if needed and not config.data[f"{role}_path"]:
        raise ValueError(f"config.data.{role}_path is required: phase {phase!r} draws {role} "
                         f"data (tau={tau}); set it with --config.data.{role}_path=...")
    run_dir = phase_workdir(workdir, phase)
    init_workdir = None
    if phase == "finetune":
      init_workdir = config.finetune.get("init_workdir") or phase_workdir(workdir, "pretrain")
    resume.preflight(config, run_dir, phase, init_workdir)  # before the data are read
    data, _ = experiment_data(config, phase, loaded=loaded)
    frozen_agent = None
    if config.agent.kind == "bc" and config.agent.awbc.enabled:
      frozen_agent = frozen_awbc_agent(config, data)
    if writer is None:
      writer = metrics_writer.make_writer(run_dir, wandb_project=config.log.wandb_project,
                                          wandb_name=config.log.get("wandb_name") or None,
                                          wandb_config=compatibility.config_to_json(config))
      own_writers.append(writer)
    runs.append(SeedRun(config, run_dir, data, writer, init_workdir, frozen_agent))
  try:
    return train_seeds(runs, phase=phase, progress=progress)
  finally:
    for writer in own_writers:
      writer.close()

