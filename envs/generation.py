"""Recording scripted demonstrations as bridge-like `Episode`s, in parallel and deterministically.

Every episode has an index within its dataset; its random generator is derived from (seed, dataset
name, index) alone, so the output does not depend on the number of worker processes or on the
order in which they finish. A failed demonstration is dropped and retried from a fresh initial
state drawn from the same generator (bridge keeps successes only).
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
from envs import tasks as tasks_lib
from envs import vector_env
from ptr_jax.data.episode import Episode, make_file_path

COLLECTION = "ptr_sim"
MAX_ATTEMPTS = 20     # fresh initial states tried per episode before giving up
_SEED_STREAM_DEMOS = 1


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
  images, states, actions, poses = [], [], [], []
  solved = False
  for _ in range(max_steps):
    action = demo.act(observation.states[0], observation.object_poses[0], solved)
    if observation.images is not None:
      images.append(observation.images[0])
    states.append(observation.states[0])
    poses.append(observation.object_poses[0])
    actions.append(action.astype(np.float32))
    observation, _, successes = env.step(action[None])
    solved = bool(successes[0])
    if demo.done:
      break
  return Recording(np.stack(images) if images else None, np.stack(states).astype(np.float32),
                   np.stack(actions), np.stack(poses).astype(np.float32),
                   success=demo.done and solved, retries=demo.retries)


class _Worker:
  """Per-process cache of environments (one GL context each), bounded to a few setups."""

  def __init__(self, image_size: int | None, seed: int,
               demo_config: demonstrator_lib.DemoConfig = demonstrator_lib.DemoConfig(),
               cache_size: int = 6):
    self.image_size, self.seed, self.cache_size = image_size, seed, cache_size
    self.demo_config = demo_config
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

  def run(self, job: EpisodeJob) -> tuple[EpisodeJob, Recording, int]:
    rng = demo_rng(self.seed, job.dataset, job.index)
    env = self.env(job.setup)
    for attempt in range(1, MAX_ATTEMPTS + 1):
      initial_state = tasks_lib.sample_initial_state(job.setup, rng)
      recording = record(env, initial_state, rng, job.max_steps, self.demo_config)
      if recording.success:
        return job, recording, attempt
    raise RuntimeError(f"{job.setup.task} in {job.setup.domain}: no successful demonstration in "
                       f"{MAX_ATTEMPTS} attempts (dataset {job.dataset}, index {job.index})")


_WORKER: _Worker | None = None


def _init_worker(image_size: int | None, seed: int, demo_config: demonstrator_lib.DemoConfig):
  global _WORKER
  # With one worker process per core, Mesa's software rasteriser (CPU rendering) should not
  # start threads of its own; GPU drivers ignore this variable.
  os.environ.setdefault("LP_NUM_THREADS", "0")
  _WORKER = _Worker(image_size, seed, demo_config)


def _run_job(job: EpisodeJob):
  return _WORKER.run(job)


def dataset_jobs(spec, size: str) -> list[EpisodeJob]:
  """The episodes of a `suites.DatasetSpec` at size "smoke" or "full", indexed in order."""
  setups = [setup for setup, count in spec.sized_setups(size) for _ in range(count)]
  return [EpisodeJob(spec.name, i, setup, spec.max_steps) for i, setup in enumerate(setups)]


def to_episode(job: EpisodeJob, recording: Recording, episode_id: int) -> Episode:
  """A recording as a bridge-like `Episode` with a synthetic file_path."""
  if recording.images is None:
    raise ValueError("to_episode: the recording has no images (record with image_size set)")
  task_folder = job.setup.task.instruction.replace(" ", "_")
  return Episode(
      images={"image_0": recording.images}, states=recording.states, actions=recording.actions,
      language_instruction=job.setup.task.instruction,
      file_path=make_file_path(COLLECTION, job.setup.domain, task_folder, job.dataset, job.split),
      episode_id=episode_id)


@dataclasses.dataclass
class GenerationStats:
  """episodes: kept; attempts: demonstrations run (failures included); steps: kept steps;
  seconds: wall time; workers: processes used."""

  episodes: int
  attempts: int
  steps: int
  retries: int
  seconds: float
  workers: int

  @property
  def episodes_per_second_per_core(self) -> float:
    return self.episodes / self.seconds / self.workers


def record_jobs(jobs: Sequence[EpisodeJob], *, seed: int, image_size: int | None = 64,
                workers: int = 1, progress: bool = True, description: str = "episodes",
                demo_config: demonstrator_lib.DemoConfig = demonstrator_lib.DemoConfig()
                ) -> list[tuple[EpisodeJob, Recording, int]]:
  """Records all jobs (in `workers` processes when > 1): [(job, recording, attempts)] in job
  order. image_size None records without rendering (no images). Deterministic given (jobs,
  seed, demo_config): rendering draws nothing from the demonstrators' generators."""
  if workers < 1:
    raise ValueError(f"workers must be >= 1, got {workers}")
  if not jobs:
    raise ValueError("record_jobs: no jobs")
  results = []
  bar = tqdm.tqdm(total=len(jobs), desc=description, disable=not progress, unit="ep")
  if workers == 1:
    worker = _Worker(image_size, seed, demo_config)
    try:
      for job in jobs:
        results.append(worker.run(job))
        bar.update()
    finally:
      worker.close()
  else:
    context = multiprocessing.get_context("spawn")  # no GL context or thread pool crosses a fork
    with context.Pool(workers, initializer=_init_worker,
                      initargs=(image_size, seed, demo_config)) as pool:
      # Small chunks keep the bar moving; jobs of one setup are adjacent, so each worker still
      # reuses its cached environment.
      chunksize = max(1, min(8, len(jobs) // (workers * 8)))
      for result in pool.imap(_run_job, jobs, chunksize=chunksize):
        results.append(result)
        bar.update()
  bar.close()
  return results


def generate(jobs: Sequence[EpisodeJob], *, seed: int, image_size: int = 64, workers: int = 1,
             progress: bool = True, description: str = "episodes"
             ) -> tuple[list[Episode], GenerationStats]:
  """Records all jobs (`record_jobs`) as episodes, in job order with episode_id = position.
  Deterministic given (jobs, seed, image_size)."""
  start = time.perf_counter()
  results = record_jobs(jobs, seed=seed, image_size=image_size, workers=workers,
                        progress=progress, description=description)
  episodes = [to_episode(job, rec, i) for i, (job, rec, _) in enumerate(results)]
  stats = GenerationStats(
      episodes=len(episodes), attempts=sum(a for _, _, a in results),
      steps=sum(len(e) for e in episodes), retries=sum(r.retries for _, r, _ in results),
      seconds=time.perf_counter() - start, workers=workers)
  return episodes, stats


def save_episodes(path: str, episodes: Sequence[Episode]) -> None:
  """Writes episodes to one .npz file (TF-free; `load_episodes` reads it back)."""
  if not episodes:
    raise ValueError("save_episodes: no episodes")
  arrays = {}
  meta = []
  for i, episode in enumerate(episodes):
    for key, frames in episode.images.items():
      arrays[f"{i}/images/{key}"] = frames
    arrays[f"{i}/states"] = episode.states
    arrays[f"{i}/actions"] = episode.actions
    meta.append((sorted(episode.images), episode.language_instruction, episode.file_path,
                 episode.episode_id))
  arrays["meta"] = np.frombuffer(pickle.dumps(meta), np.uint8)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  temporary = path + ".tmp.npz"
  np.savez(temporary, **arrays)
  os.replace(temporary, path)


def load_episodes(path: str) -> list[Episode]:
  """Reads the episodes `save_episodes` wrote."""
  with np.load(path) as data:
    meta = pickle.loads(data["meta"].tobytes())
    return [Episode(images={key: data[f"{i}/images/{key}"] for key in keys},
                    states=data[f"{i}/states"], actions=data[f"{i}/actions"],
                    language_instruction=instruction, file_path=file_path,
                    episode_id=int(episode_id))
            for i, (keys, instruction, file_path, episode_id) in enumerate(meta)]
