"""Recording scripted demonstrations as bridge-like `Episode`s, in parallel and deterministically,
and the TF-free npz datasets that record the scene version they were made with.

Every episode has an index within its dataset; its random generator is derived from (seed, dataset
name, index) alone, so the output does not depend on the number of worker processes or on the
order in which they finish. A failed demonstration is retried from a fresh initial state drawn
from the same generator until one succeeds; the failed attempts are dropped (bridge keeps
successes only) or, with keep_failures, kept too, each labelled with its outcome and its sparse
per-step reward (`load_outcomes`; `load_episodes` skips them unless asked).

Scene versions: every episode's file_path names its collection "ptr_sim_v<version>" and every npz
file stores the version; `load_episodes` refuses a file of another version (or of none: the
first scene's files, collection "ptr_sim") or one that mixes versions, so every file a training
run reads holds this scene's episodes only.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import pickle
import time
from typing import Sequence

import numpy as np
import tqdm

from envs import demonstrator as demonstrator_lib
from envs import scene as scene_lib
from envs import suites
from envs import tasks as tasks_lib
from envs import vector_env
from ptr_jax.data.episode import Episode, make_file_path
from ptr_jax.data.metadata import SIM_COLLECTION_PREFIX, scene_version_of

COLLECTION = f"{SIM_COLLECTION_PREFIX}{scene_lib.SCENE_VERSION}"
MAX_ATTEMPTS = 20     # fresh initial states tried per episode before giving up
_SEED_STREAM_DEMOS = 1
_FORMAT_KEY = "scene_version"   # the npz entry holding the scene version


@dataclasses.dataclass(frozen=True)
class EpisodeJob:
  """One episode to record: `index` within dataset `dataset`, of `setup`, at most `max_steps`."""

  dataset: str
  index: int
  setup: tasks_lib.TaskSetup
  max_steps: int
  split: str = "train"


@dataclasses.dataclass
class Recording:
  """A demonstration: raw arrays (T steps) and how it went."""

  images: np.ndarray | None   # (T, H, W, 3) uint8; None when the env does not render
  states: np.ndarray      # (T, 7) float32
  actions: np.ndarray     # (T, 7) float32 raw bridge actions
  object_poses: np.ndarray  # (T, K, 7) float32 privileged object poses (not in the episodes)
  rewards: np.ndarray     # (T,) float32: 1 after the steps at whose end the task is solved
  success: bool
  retries: int            # grasps the demonstrator noticed had failed and redid


def demo_rng(seed: int, dataset: str, index: int) -> np.random.Generator:
  """The generator of one demonstration; disjoint from the evaluation streams by construction."""
  return np.random.default_rng(
      [seed, _SEED_STREAM_DEMOS, tasks_lib.stable_seed(dataset), index])


def record(env: vector_env.VectorEnv, initial_state: tasks_lib.InitialState,
           rng: np.random.Generator, max_steps: int,
           config: demonstrator_lib.DemoConfig = demonstrator_lib.DemoConfig()) -> Recording:
  """Runs the scripted demonstrator in a one-environment `env` from `initial_state`."""
  if env.num_envs != 1:
    raise ValueError(f"record needs a one-environment VectorEnv, got {env.num_envs}")
  demo = demonstrator_lib.PickPlaceDemonstrator(env.setup, rng, config)
  observation = env.reset([initial_state])
  images, states, actions, poses, rewards = [], [], [], [], []
  solved = False
  for _ in range(max_steps):
    action = demo.act(observation.states[0], observation.object_poses[0], solved)
    if observation.images is not None:
      images.append(observation.images[0])
    states.append(observation.states[0])
    poses.append(observation.object_poses[0])
    actions.append(action.astype(np.float32))
    observation, reward, successes = env.step(action[None])
    rewards.append(reward[0])
    solved = bool(successes[0])
    if demo.done:
      break
  return Recording(np.stack(images) if images else None, np.stack(states).astype(np.float32),
                   np.stack(actions), np.stack(poses).astype(np.float32),
                   np.asarray(rewards, np.float32), success=demo.done and solved,
                   retries=demo.retries)


class _Worker:
  """Per-process cache of environments (one GL context each), bounded to a few setups."""

  def __init__(self, image_size: int | None, seed: int,
               demo_config: demonstrator_lib.DemoConfig = demonstrator_lib.DemoConfig(),
               keep_failures: bool = False, cache_size: int = 6):
    self.image_size, self.seed, self.cache_size = image_size, seed, cache_size
    self.demo_config, self.keep_failures = demo_config, keep_failures
    self.envs: dict[tasks_lib.TaskSetup, vector_env.VectorEnv] = {}

  def env(self, setup):
    if setup not in self.envs:
      if len(self.envs) >= self.cache_size:
        oldest = next(iter(self.envs))
        self.envs.pop(oldest).close()
      self.envs[setup] = vector_env.VectorEnv(setup, 1, image_size=self.image_size, threads=1)
    return self.envs[setup]

  def close(self):
    for env in self.envs.values():
      env.close()
    self.envs.clear()

  def run(self, job: EpisodeJob) -> tuple[EpisodeJob, list[Recording], int]:
    """(job, recordings, attempts): the successful recording, after the failed attempts before
    it when keep_failures."""
    rng = demo_rng(self.seed, job.dataset, job.index)
    env = self.env(job.setup)
    failures = []
    for attempt in range(1, MAX_ATTEMPTS + 1):
      initial_state = tasks_lib.sample_initial_state(job.setup, rng)
      recording = record(env, initial_state, rng, job.max_steps, self.demo_config)
      if recording.success:
        return job, failures + [recording], attempt
      if self.keep_failures:
        failures.append(recording)
    raise RuntimeError(f"{job.setup.task} in {job.setup.domain}: no successful demonstration in "
                       f"{MAX_ATTEMPTS} attempts (dataset {job.dataset}, index {job.index})")


_WORKER: _Worker | None = None


def _init_worker(image_size: int | None, seed: int, demo_config: demonstrator_lib.DemoConfig,
                 keep_failures: bool):
  global _WORKER
  # With one worker process per core, Mesa's software rasteriser (CPU rendering) should not
  # start threads of its own; GPU drivers ignore this variable.
  os.environ.setdefault("LP_NUM_THREADS", "0")
  _WORKER = _Worker(image_size, seed, demo_config, keep_failures)


def _run_job(job: EpisodeJob):
  return _WORKER.run(job)


def dataset_jobs(spec, size: str) -> list[EpisodeJob]:
  """The episodes of a `suites.DatasetSpec` at size "smoke" or "full", indexed in order, each
  at most its task's horizon long."""
  setups = [setup for setup, count in spec.sized_setups(size) for _ in range(count)]
  return [EpisodeJob(spec.name, i, setup, suites.horizon(setup.task))
          for i, setup in enumerate(setups)]


def to_episode(job: EpisodeJob, recording: Recording, episode_id: int) -> Episode:
  """A recording as a bridge-like `Episode` with a synthetic file_path (its collection names the
  scene version)."""
  if recording.images is None:
    raise ValueError("to_episode: the recording has no images (record with image_size set)")
  task_folder = job.setup.task.instruction.replace(" ", "_")
  return Episode(
      images={"image_0": recording.images}, states=recording.states, actions=recording.actions,
      language_instruction=job.setup.task.instruction,
      file_path=make_file_path(COLLECTION, job.setup.domain, task_folder, job.dataset, job.split),
      episode_id=episode_id)


@dataclasses.dataclass(frozen=True)
class Outcome:
  """How a recorded episode went: success, and its sparse reward per step ((T,) float32, 1 after
  the steps at whose end the task is solved; None where a file was saved without outcomes)."""

  success: bool
  rewards: np.ndarray | None


@dataclasses.dataclass
class GenerationStats:
  """episodes: kept (failures included when kept); failures: failed attempts kept; attempts:
  demonstrations run (failures included); steps: kept steps; retries: grasps the demonstrators
  redid; seconds: wall time; workers: processes used; outcomes: each kept episode's, in order
  (what `save_episodes` stores beside them)."""

  episodes: int
  failures: int
  attempts: int
  steps: int
  retries: int
  seconds: float
  workers: int
  outcomes: list[Outcome] = dataclasses.field(default_factory=list, repr=False)

  @property
  def episodes_per_second_per_core(self) -> float:
    return self.episodes / self.seconds / self.workers


def record_jobs(jobs: Sequence[EpisodeJob], *, seed: int,
                image_size: int | None = scene_lib.DEFAULT_IMAGE_SIZE, workers: int = 1,
                progress: bool = True, description: str = "episodes",
                demo_config: demonstrator_lib.DemoConfig = demonstrator_lib.DemoConfig(),
                keep_failures: bool = False) -> list[tuple[EpisodeJob, list[Recording], int]]:
  """Records all jobs (in `workers` processes when > 1): [(job, recordings, attempts)] in job
  order, recordings = [the success] or, with keep_failures, the failed attempts before it and
  the success. image_size None records without rendering (no images). Deterministic given
  (jobs, seed, demo_config): rendering draws nothing from the demonstrators' generators."""
  if workers < 1:
    raise ValueError(f"workers must be >= 1, got {workers}")
  if not jobs:
    raise ValueError("record_jobs: no jobs")
  if image_size is not None:
    scene_lib.check_image_size(image_size)
  results = []
  bar = tqdm.tqdm(total=len(jobs), desc=description, disable=not progress, unit="ep")
  if workers == 1:
    worker = _Worker(image_size, seed, demo_config, keep_failures)
    try:
      for job in jobs:
        results.append(worker.run(job))
        bar.update()
    finally:
      worker.close()
  else:
    context = multiprocessing.get_context("spawn")  # no GL context or thread pool crosses a fork
    with context.Pool(workers, initializer=_init_worker,
                      initargs=(image_size, seed, demo_config, keep_failures)) as pool:
      # Small chunks keep the bar moving; jobs of one setup are adjacent, so each worker still
      # reuses its cached environment.
      chunksize = max(1, min(8, len(jobs) // (workers * 8)))
      for result in pool.imap(_run_job, jobs, chunksize=chunksize):
        results.append(result)
        bar.update()
  bar.close()
  return results


def generate(jobs: Sequence[EpisodeJob], *, seed: int,
             image_size: int = scene_lib.DEFAULT_IMAGE_SIZE, workers: int = 1,
             progress: bool = True, description: str = "episodes",
             demo_config: demonstrator_lib.DemoConfig = demonstrator_lib.DemoConfig(),
             keep_failures: bool = False) -> tuple[list[Episode], GenerationStats]:
  """Records all jobs (`record_jobs`) as episodes, in job order with episode_id = position
  (successes only unless keep_failures; stats.outcomes says which). Deterministic given (jobs,
  seed, image_size, demo_config, keep_failures)."""
  start = time.perf_counter()
  results = record_jobs(jobs, seed=seed, image_size=image_size, workers=workers,
                        progress=progress, description=description, demo_config=demo_config,
                        keep_failures=keep_failures)
  episodes, outcomes = [], []
  for job, recordings, _ in results:
    for recording in recordings:
      episodes.append(to_episode(job, recording, len(episodes)))
      outcomes.append(Outcome(recording.success, recording.rewards))
  stats = GenerationStats(
      episodes=len(episodes), failures=sum(not o.success for o in outcomes),
      attempts=sum(a for _, _, a in results), steps=sum(len(e) for e in episodes),
      retries=sum(r.retries for _, rs, _ in results for r in rs),
      seconds=time.perf_counter() - start, workers=workers, outcomes=outcomes)
  return episodes, stats


def check_scene_versions(file_paths: Sequence[str], source: str = "dataset") -> None:
  """Raises unless every simulated episode among `file_paths` was made with this simulator's
  scene version: training on another version's data, or on a mix, would mean training on
  scenes the evaluation never shows. (Episodes of other collections, e.g. the tests' toy
  bridge episodes, carry no scene version and pass.)"""
  versions = sorted({v for v in map(scene_version_of, file_paths) if v is not None})
  if versions and versions != [scene_lib.SCENE_VERSION]:
    raise ValueError(f"{source}: simulated episodes of scene version(s) "
                     f"{', '.join(map(str, versions))}; this simulator is scene version "
                     f"{scene_lib.SCENE_VERSION}, the only one it can train on or evaluate. "
                     "Regenerate the data with `python -m launch.generate_data`.")


def save_episodes(path: str, episodes: Sequence[Episode],
                  outcomes: Sequence[Outcome] | None = None) -> None:
  """Writes episodes (and their outcomes; None: all successes) to one .npz file, with the scene
  version (TF-free; `load_episodes` reads it back)."""
  if not episodes:
    raise ValueError("save_episodes: no episodes")
  if outcomes is not None and len(outcomes) != len(episodes):
    raise ValueError(f"save_episodes: {len(outcomes)} outcomes for {len(episodes)} episodes")
  check_scene_versions([e.file_path for e in episodes], f"save_episodes({path!r})")
  arrays = {_FORMAT_KEY: np.array(scene_lib.SCENE_VERSION)}
  meta = []
  for i, episode in enumerate(episodes):
    for key, frames in episode.images.items():
      arrays[f"{i}/images/{key}"] = frames
    arrays[f"{i}/states"] = episode.states
    arrays[f"{i}/actions"] = episode.actions
    if outcomes is not None and outcomes[i].rewards is not None:
      arrays[f"{i}/rewards"] = np.asarray(outcomes[i].rewards, np.float32)
    success = True if outcomes is None else bool(outcomes[i].success)
    meta.append((sorted(episode.images), episode.language_instruction, episode.file_path,
                 episode.episode_id, success))
  arrays["meta"] = np.frombuffer(pickle.dumps(meta), np.uint8)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  temporary = path + ".tmp.npz"
  np.savez(temporary, **arrays)
  os.replace(temporary, path)


def _read_meta(data, path: str) -> list[tuple]:
  """The episode table of an npz dataset, after checking its scene version."""
  stored = int(data[_FORMAT_KEY]) if _FORMAT_KEY in data.files else None
  if stored != scene_lib.SCENE_VERSION:
    version = ("no scene version (the first scene's data, version 1)" if stored is None else
               f"scene version {stored}")
    raise ValueError(f"{path}: a dataset of {version}; this simulator is scene version "
                     f"{scene_lib.SCENE_VERSION}. Regenerate it with `python -m "
                     "launch.generate_data`.")
  meta = pickle.loads(data["meta"].tobytes())
  check_scene_versions([entry[2] for entry in meta], path)
  return meta


def load_episodes(path: str, include_failures: bool = False) -> list[Episode]:
  """Reads the episodes `save_episodes` wrote: the successful ones, or all with
  include_failures. Raises for a file of another scene version (`check_scene_versions`)."""
  with np.load(path) as data:
    meta = _read_meta(data, path)
    return [Episode(images={key: data[f"{i}/images/{key}"] for key in keys},
                    states=data[f"{i}/states"], actions=data[f"{i}/actions"],
                    language_instruction=instruction, file_path=file_path,
                    episode_id=int(episode_id))
            for i, (keys, instruction, file_path, episode_id, success) in enumerate(meta)
            if success or include_failures]


def load_outcomes(path: str) -> list[Outcome]:
  """Every episode's outcome, in file order (failures included): its success and sparse
  per-step reward (None where the file was saved without outcomes)."""
  with np.load(path) as data:
    meta = _read_meta(data, path)
    return [Outcome(bool(entry[4]),
                    data[f"{i}/rewards"] if f"{i}/rewards" in data.files else None)
            for i, entry in enumerate(meta)]
