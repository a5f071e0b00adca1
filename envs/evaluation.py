"""Batched evaluation of a policy on a suite task: success rate with a Wilson 95% interval,
per-episode returns, rollout GIFs, and a contact sheet of the visual domains.

Initial states are fixed per (task, seed) and drawn from a random stream that no demonstration
uses (`eval_initial_states`), so evaluation never starts where a demonstration did.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Callable

import imageio
import numpy as np
import tqdm
from PIL import Image, ImageDraw
from scipy import stats

from envs import demonstrator as demonstrator_lib
from envs import robot
from envs import scene as scene_lib
from envs import suites as suites_lib
from envs import tasks as tasks_lib
from envs import vector_env
from ptr_jax.types import ActionBounds

PolicyFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
_SEED_STREAM_EVAL = 2
_SEED_STREAM_EVAL_DEMO = 3
DEFAULT_BATCH = {"mujoco": 16, "mjx": 64}
LIFT_HEIGHT = demonstrator_lib.LIFT_HEIGHT   # [m] lifted: this far above its start at some step


def close_offset(states: np.ndarray, object_poses: np.ndarray) -> np.ndarray:
  """(...,) horizontal distance [m] from the EEF (states (..., 7)) to the centre of the task's
  first object (object_poses (..., K, 7)): EvalResult.first_close_offset at the first close."""
  return np.linalg.norm(states[..., :2] - object_poses[..., 0, :2], axis=-1)


def close_height(states: np.ndarray, object_poses: np.ndarray) -> np.ndarray:
  """(...,) height [m] of the EEF above the centre of the task's first object (negative below):
  EvalResult.first_close_height at the first close."""
  return states[..., 2] - object_poses[..., 0, 2]


def wilson_interval(successes: int, trials: int,
                    confidence: float = 0.95) -> tuple[float, float]:
  """Wilson score interval for a binomial proportion (scipy's, without continuity correction)."""
  if trials <= 0:
    raise ValueError(f"wilson_interval needs trials > 0, got {trials}")
  if not 0 <= successes <= trials:
    raise ValueError(f"successes must be in [0, {trials}], got {successes}")
  interval = stats.binomtest(successes, trials).proportion_ci(confidence_level=confidence,
                                                             method="wilson")
  return float(interval.low), float(interval.high)


@dataclasses.dataclass
class EvalResult:
  """successes: (E,) bool, solved at any step; returns: (E,) float, sum of per-step rewards
  (1 while solved); first_success_step: (E,) int, -1 when never solved; first_close_offset:
  (E,) float, the horizontal distance [m] from the EEF to the centre of the task's first object
  when the gripper is first commanded to close, NaN when it never is; first_close_height: (E,)
  float, the EEF's height [m] above that centre then (NaN likewise); first_close_step: (E,) int,
  the control step of that first close command (0: the first action), -1 when there is none;
  lifted: (E,) bool, the task's first object rose LIFT_HEIGHT above its start at some step. The
  last four are privileged
  diagnostics of the first grasp: the scripted demonstrator closes within about 1 cm of the
  centre, horizontally and vertically, and lifts the object in every successful episode.
  placed: (E, M) bool, each of the task's M object -> container moves held at some step (a
  two-object task's first stage can succeed alone); swapped: (E,) bool, at some step every task
  object lay in another task object's container (`tasks.objects_swapped`: a sort with its bins
  exchanged, which tells a policy that ignores which object goes where; False for one move)."""

  suite: str
  task: str
  backend: str
  successes: np.ndarray
  returns: np.ndarray
  first_success_step: np.ndarray
  first_close_offset: np.ndarray
  first_close_height: np.ndarray
  first_close_step: np.ndarray
  lifted: np.ndarray
  placed: np.ndarray
  swapped: np.ndarray
  video_paths: list[str]

  @property
  def num_episodes(self) -> int:
    return int(self.successes.size)

  @property
  def success_rate(self) -> float:
    return float(self.successes.mean())

  @property
  def median_first_close_offset(self) -> float | None:
    """Median over the episodes that close the gripper at all [m]; None if none does."""
    closed = self.first_close_offset[np.isfinite(self.first_close_offset)]
    return float(np.median(closed)) if closed.size else None

  @property
  def median_first_close_height(self) -> float | None:
    """Median over the episodes that close the gripper at all [m]; None if none does."""
    closed = self.first_close_height[np.isfinite(self.first_close_height)]
    return float(np.median(closed)) if closed.size else None

  @property
  def median_first_close_step(self) -> float | None:
    """Median over the episodes that close the gripper at all; None if none does."""
    closed = self.first_close_step[self.first_close_step >= 0]
    return float(np.median(closed)) if closed.size else None

  @property
  def success_steps(self) -> list[int]:
    """The step at which each successful episode succeeded, ascending (the episode lengths the
    step limit has to allow)."""
    return sorted(int(step) for step in self.first_success_step[self.first_success_step >= 0])

  @property
  def lift_rate(self) -> float:
    """The share of episodes that lifted the task's first object."""
    return float(self.lifted.mean())

  @property
  def placed_rates(self) -> list[float]:
    """Per task object, the share of episodes that put it in its container at some step."""
    return [float(rate) for rate in self.placed.mean(axis=0)]

  @property
  def swapped_rate(self) -> float:
    """The share of episodes that sorted the task's objects into each other's containers."""
    return float(self.swapped.mean())

  @property
  def closed_fraction(self) -> float:
    """The share of episodes in which the gripper was commanded to close at all."""
    return float(np.isfinite(self.first_close_offset).mean())

  @property
  def interval(self) -> tuple[float, float]:
    """Wilson 95% interval of the success rate."""
    return wilson_interval(int(self.successes.sum()), self.num_episodes)

  def to_dict(self) -> dict:
    low, high = self.interval
    return {"suite": self.suite, "task": self.task, "backend": self.backend,
            "num_episodes": self.num_episodes, "success_rate": self.success_rate,
            "ci95_low": low, "ci95_high": high, "mean_return": float(self.returns.mean()),
            "median_first_close_offset": self.median_first_close_offset,
            "median_first_close_height": self.median_first_close_height,
            "median_first_close_step": self.median_first_close_step,
            "closed_fraction": self.closed_fraction, "lift_rate": self.lift_rate,
            "placed_rates": self.placed_rates, "swapped_rate": self.swapped_rate,
            "success_steps": self.success_steps,
            "episodes": self.episode_records(), "video_paths": list(self.video_paths)}

  def episode_records(self) -> list[dict]:
    """Per episode: success, its step (-1: never), the first grasp's step (-1: never closed),
    offset and height [m] (None: never closed), whether it lifted the object, so that the
    failures' grasps can be told from the successes' (docs/simulator.md), and whether it sorted
    the objects swapped."""
    def metres(value):
      return round(float(value), 4) if np.isfinite(value) else None
    return [{"success": bool(self.successes[i]), "success_step": int(self.first_success_step[i]),
             "close_step": int(self.first_close_step[i]),
             "close_offset": metres(self.first_close_offset[i]),
             "close_height": metres(self.first_close_height[i]), "lifted": bool(self.lifted[i]),
             "swapped": bool(self.swapped[i])}
            for i in range(self.num_episodes)]


def eval_initial_states(setup: tasks_lib.TaskSetup, num_episodes: int,
                        seed: int) -> list[tasks_lib.InitialState]:
  """The fixed evaluation initial states of a setup (same for every policy and back end)."""
  rng = np.random.default_rng(
      [seed, _SEED_STREAM_EVAL, tasks_lib.stable_seed(setup.task.instruction, setup.domain)])
  return [tasks_lib.sample_initial_state(setup, rng) for _ in range(num_episodes)]


def _rollouts(setup, initial_states, act, *, backend, image_size, max_steps, batch_size,
              num_videos, on_reset=None, progress: bool = False):
  """Runs episodes in batches of `batch_size` (the last batch padded so MJX compiles once).
  act(observation, solved (N,)) -> raw actions (N, 7). Returns the per-episode arrays of
  EvalResult as a dict of its field names, and frames (T, H, W, 3) of the first `num_videos`
  episodes. progress: a bar over the control steps of all batches."""
  total = len(initial_states)
  batch_size = min(batch_size, total)
  successes = np.zeros(total, bool)
  returns = np.zeros(total)
  first_success = np.full(total, -1)
  first_close = np.full(total, np.nan)
  first_close_z = np.full(total, np.nan)
  first_close_step = np.full(total, -1)
  lifted = np.zeros(total, bool)
  placed = np.zeros((total, len(setup.task.containers)), bool)
  swapped = np.zeros(total, bool)
  videos = []
  env = vector_env.VectorEnv(setup, batch_size, backend=backend, image_size=image_size)
  bar = tqdm.tqdm(total=math.ceil(total / batch_size) * max_steps, disable=not progress,
                  desc=f"evaluate {total} episodes", unit="step", dynamic_ncols=True)
  try:
    for start in range(0, total, batch_size):
      chunk = list(initial_states[start:start + batch_size])
      real = len(chunk)
      chunk += [chunk[-1]] * (batch_size - real)
      if on_reset is not None:
        on_reset(start, batch_size)
      observation = env.reset(chunk)
      keep = max(0, min(real, num_videos - start))   # episodes of this batch that get a video
      frames = [observation.images[:keep]] if keep else []
      solved = np.zeros(batch_size, bool)
      window = slice(start, start + real)
      start_z = observation.object_poses[:real, 0, 2]
      for step in range(max_steps):
        actions = act(observation, solved)
        states, poses = observation.states[:real], observation.object_poses[:real]
        closing = (actions[:real, 6] < robot.GRIPPER_THRESHOLD) & np.isnan(first_close[window])
        first_close[window] = np.where(closing, close_offset(states, poses), first_close[window])
        first_close_z[window] = np.where(closing, close_height(states, poses),
                                         first_close_z[window])
        first_close_step[window] = np.where(closing, step, first_close_step[window])
        observation, rewards, now = env.step(actions)
        lifted[window] |= observation.object_poses[:real, 0, 2] > start_z + LIFT_HEIGHT
        positions = observation.object_poses[:real, :, :3]
        placed[window] |= tasks_lib.objects_placed(setup, positions)
        swapped[window] |= tasks_lib.objects_swapped(setup, positions)
        first_success[window] = np.where(now[:real] & ~solved[:real], step + 1,
                                         first_success[window])
        solved |= now
        returns[window] += rewards[:real]
        bar.update(1)
        if keep:
          frames.append(observation.images[:keep])
      successes[start:start + real] = solved[:real]
      bar.set_postfix(successes=int(successes.sum()))
      videos += [np.stack([f[i] for f in frames]) for i in range(keep)]
  finally:
    bar.close()
    env.close()
  episodes = dict(successes=successes, returns=returns, first_success_step=first_success,
                  first_close_offset=first_close, first_close_height=first_close_z,
                  first_close_step=first_close_step, lifted=lifted, placed=placed,
                  swapped=swapped)
  return episodes, videos


def _save_videos(videos, video_dir, stem) -> list[str]:
  os.makedirs(video_dir, exist_ok=True)
  paths = []
  for i, frames in enumerate(videos):
    path = os.path.join(video_dir, f"{stem}_{i:03d}.gif")
    imageio.mimsave(path, list(frames), duration=1000 / 5.0, loop=0)   # 5 Hz, in milliseconds
    paths.append(path)
  return paths


def _stem(task: str, backend: str) -> str:
  return task.replace(" ", "_") + "_" + backend


def evaluate(policy_fn: PolicyFn, *, suite: str | suites_lib.Suite, task: str,
             num_episodes: int, seed: int, backend: str = "mujoco",
             image_size: int | None = scene_lib.DEFAULT_IMAGE_SIZE,
             video_dir: str | None = None, num_videos: int = 4, batch_size: int | None = None,
             max_steps: int | None = None, action_bounds: ActionBounds = ActionBounds(),
             progress: bool = True, privileged: bool = False) -> EvalResult:
  """Rolls out `policy_fn` on the fixed initial states of `task` in `suite`.

  policy_fn(images (N, H, W, 3) uint8, states (N, 7) float32) -> actions (N, 7) in [-1, 1]
  (normalised with `action_bounds`; out-of-range values are clipped). batch_size: environments
  run at once (default 16 for "mujoco", 64 for "mjx"). max_steps: default `suite.max_steps(task)`.
  video_dir: when set, GIFs of the first `num_videos` episodes are written there.
  progress: a progress bar over the control steps.
  privileged: policy_fn(images, states, object_poses (N, K, 7)) instead, for probes of the data
  that bypass vision (`experiments/probes/state_bc.py`); image_size None then skips rendering (images
  None) unless video_dir is set. Such a policy is not comparable with an image policy.
  """
  suite = suites_lib.get_suite(suite) if isinstance(suite, str) else suite
  if num_episodes < 1:
    raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
  if image_size is not None:
    scene_lib.check_image_size(image_size)
  setup = suite.setup(task)
  initial_states = eval_initial_states(setup, num_episodes, seed)

  def act(observation, solved):
    privileged_input = (observation.object_poses,) if privileged else ()
    actions = np.asarray(policy_fn(observation.images, observation.states, *privileged_input),
                         np.float32)
    if actions.shape != (observation.states.shape[0], 7):
      raise ValueError(f"policy_fn returned shape {actions.shape}, expected "
                       f"({observation.states.shape[0]}, 7)")
    if not np.all(np.isfinite(actions)):
      raise ValueError("policy_fn returned NaN or inf actions")
    return action_bounds.unnormalize(actions)

  episodes, videos = _rollouts(
      setup, initial_states, act, backend=backend,
      image_size=image_size or (scene_lib.DEFAULT_IMAGE_SIZE if video_dir else None),
      max_steps=max_steps or suite.max_steps(task),
      batch_size=batch_size or DEFAULT_BATCH[backend],
      num_videos=num_videos if video_dir else 0, progress=progress)
  paths = _save_videos(videos, video_dir, _stem(task, backend)) if video_dir else []
  return EvalResult(suite.name, task, backend, **episodes, video_paths=paths)


def evaluate_demonstrator(*, suite: str | suites_lib.Suite, task: str, num_episodes: int,
                          seed: int, backend: str = "mujoco", batch_size: int | None = None,
                          image_size: int | None = None, video_dir: str | None = None,
                          num_videos: int = 4, progress: bool = True,
                          demo_config: demonstrator_lib.DemoConfig = demonstrator_lib.DemoConfig(),
                          ) -> EvalResult:
  """The scripted demonstrator on the evaluation initial states (the back-end parity check).

  Each episode's demonstrator noise comes from (seed, episode index), so both back ends face the
  same initial states and the same demonstrator randomness; only their physics differ.
  demo_config: its variation (e.g. a fixed grasp error, `benchmarks/grasp_tolerance.py`).
  """
  suite = suites_lib.get_suite(suite) if isinstance(suite, str) else suite
  setup = suite.setup(task)
  initial_states = eval_initial_states(setup, num_episodes, seed)
  demos = []

  def on_reset(start, count):
    demos[:] = [demonstrator_lib.PickPlaceDemonstrator(
        setup, np.random.default_rng([seed, _SEED_STREAM_EVAL_DEMO, start + i]), demo_config)
        for i in range(count)]

  def act(observation, solved):
    return np.stack([demo.act(observation.states[i], observation.object_poses[i], solved[i])
                     for i, demo in enumerate(demos)])

  episodes, videos = _rollouts(
      setup, initial_states, act, backend=backend,
      image_size=image_size or (scene_lib.DEFAULT_IMAGE_SIZE if video_dir else None),
      max_steps=suite.max_steps(task), batch_size=batch_size or DEFAULT_BATCH[backend],
      num_videos=num_videos if video_dir else 0, on_reset=on_reset, progress=progress)
  paths = _save_videos(videos, video_dir, _stem(task, backend) + "_demo") if video_dir else []
  return EvalResult(suite.name, task, backend, **episodes, video_paths=paths)


def domain_contact_sheet(path: str, *, image_size: int = scene_lib.DEFAULT_IMAGE_SIZE,
                         scale: int | None = None, seed: int = 0,
                         task: tasks_lib.Task = tasks_lib.bin_sort(*suites_lib.TARGET_PAIR),
                         distractors: tuple[str, ...] = ()) -> str:
  """A PNG with one labelled start frame per visual domain (held-out domains marked), rendered at
  `image_size` (the policy's resolution) and shown `scale` times larger pixel for pixel (None:
  256 pixels a side), each labelled with its objects' pixel sizes (`envs.camera`)."""
  from envs import camera  # pylint: disable=import-outside-toplevel

  scene_lib.check_image_size(image_size)
  scale = scale or max(1, 256 // image_size)
  side, header = image_size * scale, 28
  tiles = []
  for domain in scene_lib.DOMAINS:
    setup = tasks_lib.TaskSetup(task, domain, distractors)
    state = tasks_lib.sample_initial_state(setup, np.random.default_rng(seed))
    env = vector_env.VectorEnv(setup, 1, image_size=image_size)
    try:
      tile = Image.fromarray(env.reset([state]).images[0]).resize((side, side), Image.NEAREST)
    finally:
      env.close()
    sizes = camera.pixel_sizes(setup, state, image_size)
    label = domain + (" (held out)" if domain in scene_lib.HELD_OUT_DOMAINS else "")
    detail = ", ".join(f"{name.split()[-1]} {size:.1f}px" for name, size in sizes.items())
    canvas = Image.new("RGB", (side, side + header), "white")
    canvas.paste(tile, (0, header))
    draw = ImageDraw.Draw(canvas)
    draw.text((2, 1), label, fill="black")
    draw.text((2, 14), detail, fill="black")
    tiles.append(canvas)
  columns = min(4, len(tiles))
  rows = math.ceil(len(tiles) / columns)
  sheet = Image.new("RGB", (columns * side, rows * (side + header)), "white")
  for i, tile in enumerate(tiles):
    sheet.paste(tile, ((i % columns) * side, (i // columns) * (side + header)))
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  sheet.save(path)
  return path
