"""Scripted pick-and-place demonstrators with teleoperator-like variation.

The demonstrator reads privileged object poses and the 7-D state and emits raw bridge actions.
Variation per episode and per segment, drawn from its own generator: hover and carry heights,
detours on the approach, per-segment speed, short pauses, per-step jitter with small corrections,
where over the container it lets go, and now and then an imprecise grasp that misses; a missed or
dropped object is noticed after the lift and the grasp is retried, as a teleoperator would.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from envs import scene as scene_lib
from envs import tasks as tasks_lib

MAX_STEP = 0.05      # bridge bound on |delta xyz| per step [m]
MAX_TURN = 0.25      # bridge bound on |delta rpy| per step [rad]
MIN_GRASP_HEIGHT = 0.018  # lowest EEF height for a grasp: fingertips clear the table [m]
BLOCKED_STEPS = 4         # moving steps over which the EEF ...
BLOCKED_DISTANCE = 0.006  # ... advanced less than this [m] counts as blocked


LIFT_HEIGHT = 0.03   # [m] an object counts as lifted once this far above where it rests


@dataclasses.dataclass(frozen=True)
class DemoConfig:
  """Ranges of the demonstrator's variation (uniform unless said otherwise)."""

  speed: tuple[float, float] = (0.55, 1.0)     # fraction of MAX_STEP per segment
  # The descent onto the object at its own speed range (None: `speed`, as every segment), so
  # that the steps that centre the gripper on the object are demonstrated more densely.
  descend_speed: tuple[float, float] | None = None
  hover_height: tuple[float, float] = (0.06, 0.10)   # above the grasp point [m]
  carry_height: tuple[float, float] = (0.12, 0.16)   # EEF height while carrying [m]
  release_height: tuple[float, float] = (0.035, 0.06)  # above the container rim [m]
  release_jitter: float = 0.025    # spread of the release point around the container centre [m]
  detour_probability: float = 0.35  # approach through a random via point
  pause_probability: float = 0.04   # per step: stop for 1-2 steps
  jitter: float = 0.0025            # per-step action noise std [m]
  miss_probability: float = 0.08    # first grasp attempt lands beside the object
  miss_offset: tuple[float, float] = (0.035, 0.045)
  close_steps: tuple[int, int] = (2, 3)
  # A fixed error of every grasp [m]: along the fingers' closing axis, across it, and up. Off in
  # the data; `benchmarks/grasp_tolerance.py` measures how much of it a grasp survives.
  grasp_error: tuple[float, float, float] = (0.0, 0.0, 0.0)
  post_success_steps: tuple[int, int] = (2, 4)  # steps recorded after the task is done


def object_yaw(quaternion: np.ndarray) -> float:
  """Yaw [rad] of an object's x axis from its wxyz quaternion."""
  w, x, y, z = quaternion
  return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _wrap(angle: float) -> float:
  return float((angle + np.pi) % (2 * np.pi) - np.pi)


class PickPlaceDemonstrator:
  """Solves a task (one or several object -> container moves, in order) for one environment.

  Call `act(state, object_poses, solved)` once per control step; `done` turns True a few steps after
  the task first succeeds (`post_success_steps`), which is where a bridge-like episode ends.
  """

  def __init__(self, setup: tasks_lib.TaskSetup, rng: np.random.Generator,
               config: DemoConfig = DemoConfig()):
    self._setup = setup
    self._scene = setup.scene
    self._rng = rng
    self._config = config
    self._subtask = 0
    self._phase = "approach"
    self._waypoints: list[tuple[np.ndarray, float, float]] = []  # (xyz, yaw, gripper)
    self._speed = 1.0
    self._pause = 0
    self._hold = 0
    self._attempt = 0
    self._post_steps = None
    self._recent = []   # EEF positions of the last moving steps, to notice being blocked
    self.done = False
    self.retries = 0

  # -- geometry helpers ---------------------------------------------------------------------------
  def _object(self, object_poses, index):
    name = self._setup.task.objects[index]
    return scene_lib.OBJECTS[name], object_poses[index]

  def _grasp_pose(self, object_poses, current_yaw):
    spec, pose = self._object(object_poses, self._subtask)
    yaw = object_yaw(pose[3:7])
    offset = np.asarray(spec.grasp_offset)
    rotation = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    point = np.array([*(pose[:2] + rotation @ offset[:2]),
                      max(pose[2] + offset[2], MIN_GRASP_HEIGHT)])
    # The two fingers are alike, so a grasp repeats every pi (or the object's own period).
    period = min(spec.yaw_period, np.pi)
    grasp_yaw = yaw + spec.grasp_yaw
    grasp_yaw = current_yaw + _wrap((grasp_yaw - current_yaw) * (2 * np.pi / period)) * (
        period / (2 * np.pi))
    return point, grasp_yaw

  def _new_segment(self, waypoints, speed: tuple[float, float] | None = None):
    self._waypoints = waypoints
    self._speed = self._rng.uniform(*(speed or self._config.speed))

  # -- planning ------------------------------------------------------------------------------------
  def _plan(self, state, object_poses):
    cfg, rng = self._config, self._rng
    position, yaw = state[:3], float(state[5])
    if self._phase == "approach":
      point, grasp_yaw = self._grasp_pose(object_poses, yaw)
      hover = point + (0, 0, rng.uniform(*cfg.hover_height))
      path = []
      if rng.uniform() < cfg.detour_probability:
        via = (position + hover) / 2 + rng.normal(0, 0.03, 3) * (1, 1, 0.5)
        via[2] = max(via[2], hover[2])
        path.append((via, yaw + (grasp_yaw - yaw) / 2, 1.0))
      path.append((hover, grasp_yaw, 1.0))
      self._new_segment(path)
    elif self._phase == "descend":
      point, grasp_yaw = self._grasp_pose(object_poses, yaw)
      # The fingers close along (-sin, cos) of the yaw.
      closing_axis = np.array([-np.sin(grasp_yaw), np.cos(grasp_yaw)])
      across_axis = np.array([np.cos(grasp_yaw), np.sin(grasp_yaw)])
      if self._attempt == 0 and rng.uniform() < cfg.miss_probability:
        # An imprecise grasp: off by a few centimetres across the fingers' width.
        point[:2] += across_axis * rng.choice([-1.0, 1.0]) * rng.uniform(*cfg.miss_offset)
      along, across, up = cfg.grasp_error
      point[:2] += along * closing_axis + across * across_axis
      point[2] += up
      point[:2] += rng.normal(0, 0.003, 2)
      self._new_segment([(point, grasp_yaw, 1.0)], cfg.descend_speed)
    elif self._phase == "lift":
      lifted = position.copy()
      lifted[2] = rng.uniform(*cfg.carry_height)
      self._new_segment([(lifted, yaw, 0.0)])
    elif self._phase == "transport":
      container = self._setup.task.containers[self._subtask]
      center = self._scene.container_center(container)
      height = scene_lib.CONTAINERS[container].height
      # Aim the object, not the gripper, at the centre: keep the grasp's offset from the object.
      _, pose = self._object(object_poses, self._subtask)
      held_offset = position[:2] - pose[:2]
      target = np.array([*(center + held_offset + rng.normal(0, cfg.release_jitter / 2, 2)),
                         max(position[2], height + 0.08)])
      lowered = target.copy()
      lowered[2] = height + rng.uniform(*cfg.release_height)
      self._new_segment([(target, yaw, 0.0), (lowered, yaw, 0.0)])
    elif self._phase == "retreat":
      up = position + (0, 0, rng.uniform(0.03, 0.06))
      self._new_segment([(up, yaw, 1.0)])

  def _object_lifted(self, object_poses) -> bool:
    spec, pose = self._object(object_poses, self._subtask)
    return pose[2] > spec.rest_height + LIFT_HEIGHT

  def _advance(self, state, object_poses):
    """Moves to the next phase once the current waypoints are reached."""
    order = {"approach": "descend", "descend": "close", "lift": "transport",
             "transport": "release", "retreat": "approach"}
    if self._phase == "lift" and not self._object_lifted(object_poses):
      self._phase, self._attempt = "reopen", self._attempt + 1
      self.retries += 1
      self._hold = 2
      return
    if self._phase == "transport" and not self._object_lifted(object_poses):
      self._phase, self._attempt = "approach", self._attempt + 1   # dropped on the way: start over
      self.retries += 1
      return
    self._phase = order[self._phase]
    if self._phase == "close":
      self._hold = int(self._rng.integers(self._config.close_steps[0],
                                          self._config.close_steps[1] + 1))
    elif self._phase == "release":
      self._hold = 2
    elif self._phase == "approach":
      self._subtask += 1
      self._attempt = 0

  # -- acting --------------------------------------------------------------------------------------
  def act(self, state: np.ndarray, object_poses: np.ndarray, solved: bool) -> np.ndarray:
    """state: (7,) bridge state; object_poses: (K, 7); solved: whether the task is done now.
    Returns a raw action (7,) within the bridge bounds."""
    cfg, rng = self._config, self._rng
    if solved and self._post_steps is None:
      self._post_steps = int(rng.integers(cfg.post_success_steps[0],
                                          cfg.post_success_steps[1] + 1))
    if self._post_steps is not None:
      self._post_steps -= 1
      self.done = self._post_steps <= 0
      action = np.zeros(7)
      action[2] = rng.uniform(0.0, 0.02)  # drift up and away, gripper open, as teleoperators do
      action[:3] += rng.normal(0, cfg.jitter, 3)
      action[6] = 1.0
      return self._bounded(action)

    if self._phase in ("close", "release", "reopen"):
      gripper = 0.0 if self._phase == "close" else 1.0
      action = np.zeros(7)
      action[:3] = rng.normal(0, cfg.jitter / 2, 3)
      action[6] = gripper
      self._hold -= 1
      if self._hold <= 0:
        self._phase = {"close": "lift", "release": "retreat", "reopen": "approach"}[self._phase]
        if self._phase == "retreat" and self._subtask + 1 >= len(self._setup.task.objects):
          self._phase = "wait"
        self._waypoints = []
      return self._bounded(action)

    if self._phase == "wait":   # everything released; the object is still settling in the bin
      action = np.zeros(7)
      action[:3] = rng.normal(0, cfg.jitter, 3)
      action[6] = 1.0
      return self._bounded(action)

    if not self._waypoints:
      self._plan(state, object_poses)
    if self._pause > 0 or rng.uniform() < cfg.pause_probability:
      self._pause = self._pause - 1 if self._pause > 0 else int(rng.integers(0, 2))
      action = np.zeros(7)
      action[:3] = rng.normal(0, cfg.jitter / 2, 3)
      action[6] = self._waypoints[0][2]
      return self._bounded(action)

    target, target_yaw, gripper = self._waypoints[0]
    error = target - state[:3]
    yaw_error = _wrap(target_yaw - state[5])
    step_limit = MAX_STEP * self._speed
    action = np.zeros(7)
    action[:3] = np.clip(error, -step_limit, step_limit) + rng.normal(0, cfg.jitter, 3)
    action[3:5] = np.clip(-state[3:5], -MAX_TURN, MAX_TURN)   # keep the gripper vertical
    action[5] = np.clip(yaw_error, -MAX_TURN * self._speed, MAX_TURN * self._speed)
    action[6] = gripper
    tolerance = 0.006 if self._phase == "descend" else 0.012
    self._recent = (self._recent + [state[:3].copy()])[-BLOCKED_STEPS:]
    # Blocked (e.g. the fingers came down on the object after an imprecise approach): a
    # teleoperator stops pushing and carries on; a failed grasp is then noticed after the lift.
    blocked = (len(self._recent) == BLOCKED_STEPS and np.linalg.norm(error) > 2 * tolerance and
               np.linalg.norm(self._recent[-1] - self._recent[0]) < BLOCKED_DISTANCE)
    if blocked or (np.linalg.norm(error) < tolerance + step_limit * 0.2 and
                   abs(yaw_error) < 0.08):
      self._waypoints.pop(0)
      self._recent = []
      if not self._waypoints:
        self._advance(state, object_poses)
    return self._bounded(action)

  @staticmethod
  def _bounded(action: np.ndarray) -> np.ndarray:
    action = action.copy()
    action[:3] = np.clip(action[:3], -MAX_STEP, MAX_STEP)
    action[3:6] = np.clip(action[3:6], -MAX_TURN, MAX_TURN)
    action[6] = np.clip(action[6], 0.0, 1.0)
    return action
