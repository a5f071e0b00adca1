"""The scripted pick-and-place demonstrator, built like the paper's: a closed-loop proportional
controller with Gaussian action noise.

Per object -> bin move: funnel down onto the grasp point (the EEF's height above it shrinks with
the horizontal distance, so it arrives from above and never sweeps through the other object),
close once within CLOSE_DISTANCE of it, lift straight up, carry to a point above the bin, open.
A grasp that lifted nothing is noticed after the lift, and the approach starts over. Every
action gets N(0, noise) added in each dimension of the normalised [-1, 1] action (the paper's
collection used 0.1), so demonstrations differ in their paths and some fail; generation keeps
the successes unless asked to keep failures too.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from envs import robot
from envs import scene as scene_lib
from envs import tasks as tasks_lib

MAX_STEP = 0.05      # bridge bound on |delta xyz| per step [m]
MAX_TURN = 0.25      # bridge bound on |delta rpy| per step [rad]
# Half ranges of the raw action dimensions: the normalised action's noise is scaled by these.
ACTION_HALF_RANGE = np.array([MAX_STEP] * 3 + [MAX_TURN] * 3 + [0.5])
MIN_GRASP_HEIGHT = robot.FINGERTIP_BELOW_EEF + 0.004  # lowest EEF height: fingertips clear [m]
CLOSE_DISTANCE = 0.015   # [m] the gripper closes once the EEF is this close to the grasp point
LIFT_HEIGHT = 0.03       # [m] an object counts as lifted once this far above where it rests
OPEN, CLOSED = 1.0, 0.0  # raw gripper commands


@dataclasses.dataclass(frozen=True)
class DemoConfig:
  """The demonstrator's behaviour.

  noise: std of the Gaussian noise added to every dimension of the normalised action (the
    paper's data collection: 0.1; 0 for a noiseless demonstrator).
  speed: (low, high) [m per step]: the largest commanded EEF step, drawn per episode. The default
    commands the whole remaining error up to the bridge bound; the arm moves at most
    `robot.MAX_MOTION` of it (~1.9 cm of motion per step, as the paper's simulator moves), so
    far from the goal the commands exceed what the arm does, as the paper's scripted commands do.
  gain: the fraction of the remaining error commanded per step, below the speed limit.
  hover_slope: height [m] kept above the grasp point per metre of horizontal distance to it.
  hover_per_radian: height [m] kept above it per radian the gripper's yaw is still off, so that
    a turning pad never sweeps into the object.
  carry_height: (low, high) [m] EEF height while carrying, drawn per move.
  lift_clearance: [m] straight up after the grasp before moving towards the bin (the object
    then clears the bin walls on the way however near them it started).
  release_jitter: [m] std of where over the bin it lets go.
  close_steps: control steps spent closing (no motion) before lifting.
  grasp_error: a fixed error of every grasp [m]: along the fingers' closing axis, across it,
    and up. Zero in the data; `benchmarks/grasp_tolerance.py` measures how much a grasp forgives.
  post_success_steps: (low, high) steps recorded after the task is done (bridge-like endings).
  """

  noise: float = 0.1
  speed: tuple[float, float] = (MAX_STEP, MAX_STEP)
  gain: float = 1.0
  hover_slope: float = 0.8
  hover_per_radian: float = 0.3
  carry_height: tuple[float, float] = (0.10, 0.12)
  lift_clearance: float = 0.06
  release_jitter: float = 0.012
  close_steps: int = 2
  grasp_error: tuple[float, float, float] = (0.0, 0.0, 0.0)
  post_success_steps: tuple[int, int] = (1, 2)


def object_yaw(quaternion: np.ndarray) -> float:
  """Yaw [rad] of an object's x axis from its wxyz quaternion."""
  w, x, y, z = quaternion
  return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _wrap(angle: float) -> float:
  return float((angle + np.pi) % (2 * np.pi) - np.pi)


class PickPlaceDemonstrator:
  """Solves a task (one or two object -> bin moves, in order) for one environment.

  Call `act(state, object_poses, solved)` once per control step; `done` turns True a few steps
  after the task first succeeds (`post_success_steps`), which is where an episode ends.
  """

  def __init__(self, setup: tasks_lib.TaskSetup, rng: np.random.Generator,
               config: DemoConfig = DemoConfig()):
    self._setup = setup
    self._scene = setup.scene
    self._rng = rng
    self._config = config
    self._speed = rng.uniform(*config.speed)
    self._subtask = 0
    self._phase = "approach"
    self._hold = 0
    self._lift_from = 0.0
    self._carry_target = None
    self._post_steps = None
    self.done = False
    self.retries = 0

  def _grasp_pose(self, object_poses, current_yaw) -> tuple[np.ndarray, float]:
    """The EEF point and yaw [rad] to grasp the current object at, with config.grasp_error."""
    spec = scene_lib.OBJECTS[self._setup.task.objects[self._subtask]]
    pose = object_poses[self._subtask]
    period = min(spec.yaw_period, np.pi)   # the two fingers are alike
    yaw = object_yaw(pose[3:7])
    yaw = current_yaw + _wrap((yaw - current_yaw) * (2 * np.pi / period)) * (period / (2 * np.pi))
    closing = np.array([-np.sin(yaw), np.cos(yaw)])   # the fingers close along this axis
    across = np.array([np.cos(yaw), np.sin(yaw)])
    along_error, across_error, up_error = self._config.grasp_error
    point = np.array([*(pose[:2] + along_error * closing + across_error * across),
                      max(pose[2], MIN_GRASP_HEIGHT) + up_error])
    return point, yaw

  def _move(self, state, target, yaw=None) -> np.ndarray:
    """A proportional step towards `target` (and `yaw`), at most the episode's speed."""
    action = np.zeros(7)
    step = self._config.gain * (target - state[:3])
    norm = np.linalg.norm(step)
    action[:3] = step * min(1.0, self._speed / norm) if norm > 0 else step
    action[3:5] = np.clip(-state[3:5], -MAX_TURN, MAX_TURN)   # keep the gripper vertical
    if yaw is not None:
      action[5] = np.clip(_wrap(yaw - state[5]), -MAX_TURN, MAX_TURN)
    return action

  def _lifted(self, object_poses) -> bool:
    spec = scene_lib.OBJECTS[self._setup.task.objects[self._subtask]]
    return object_poses[self._subtask][2] > spec.rest_height + LIFT_HEIGHT

  def _plan(self, state, object_poses) -> tuple[np.ndarray, float]:
    """This step's action before noise, and the gripper command."""
    cfg, rng = self._config, self._rng
    position = state[:3]
    if self._phase == "approach":
      point, yaw = self._grasp_pose(object_poses, float(state[5]))
      horizontal = np.linalg.norm(point[:2] - position[:2])
      if np.linalg.norm(point - position) < CLOSE_DISTANCE and abs(_wrap(yaw - state[5])) < 0.15:
        self._phase, self._hold = "close", cfg.close_steps
        return self._move(state, position), CLOSED
      hover = point + (0.0, 0.0, cfg.hover_slope * max(horizontal - 0.005, 0.0)
                       + cfg.hover_per_radian * abs(_wrap(yaw - state[5])))
      return self._move(state, hover, yaw), OPEN
    if self._phase == "close":
      self._hold -= 1
      if self._hold <= 0:
        self._phase, self._lift_from = "lift", float(position[2])
      return self._move(state, position), CLOSED
    if self._phase == "lift":
      if position[2] < self._lift_from + cfg.lift_clearance:
        return self._move(state, position + (0.0, 0.0, MAX_STEP)), CLOSED
      if not self._lifted(object_poses):     # the grasp missed: open and approach again
        self._phase = "approach"
        self.retries += 1
        return self._move(state, position), OPEN
      center = self._scene.container_center(self._setup.task.containers[self._subtask])
      # Aim the object, not the gripper, at the bin: keep the grasp's offset from the object.
      held_offset = position[:2] - object_poses[self._subtask][:2]
      self._carry_target = np.array([*(center + held_offset
                                       + rng.normal(0.0, cfg.release_jitter, 2)),
                                     rng.uniform(*cfg.carry_height)])
      self._phase = "carry"
    if self._phase == "carry":
      if not self._lifted(object_poses):     # dropped on the way: start the move over
        self._phase = "approach"
        self.retries += 1
        return self._move(state, position), OPEN
      if np.linalg.norm(self._carry_target[:2] - position[:2]) < CLOSE_DISTANCE:
        self._phase = "release"
        return self._move(state, position), OPEN
      return self._move(state, self._carry_target), CLOSED
    if self._phase == "release":   # one step open above the bin, then the next move
      if self._subtask + 1 < len(self._setup.task.objects):
        self._subtask += 1
        self._phase = "approach"
      else:
        self._phase = "wait"
      return self._move(state, position + (0.0, 0.0, MAX_STEP)), OPEN
    # "wait": everything released; rise slowly while the object settles in its bin.
    return self._move(state, position + (0.0, 0.0, 0.01)), OPEN

  def act(self, state: np.ndarray, object_poses: np.ndarray, solved: bool) -> np.ndarray:
    """state: (7,) bridge state; object_poses: (K, 7); solved: whether the task is done now.
    Returns a raw action (7,) within the bridge bounds, noise included."""
    cfg, rng = self._config, self._rng
    if solved and self._post_steps is None:
      self._post_steps = int(rng.integers(cfg.post_success_steps[0],
                                          cfg.post_success_steps[1] + 1))
    if self._post_steps is not None:
      self._post_steps -= 1
      self.done = self._post_steps <= 0
      action, gripper = self._move(state, state[:3] + (0.0, 0.0, 0.01)), OPEN
    else:
      action, gripper = self._plan(state, object_poses)
    action[6] = gripper
    action = action + rng.normal(0.0, cfg.noise, 7) * ACTION_HALF_RANGE
    return self._bounded(action)

  @staticmethod
  def _bounded(action: np.ndarray) -> np.ndarray:
    action = action.copy()
    action[:3] = np.clip(action[:3], -MAX_STEP, MAX_STEP)
    action[3:6] = np.clip(action[3:6], -MAX_TURN, MAX_TURN)
    action[6] = np.clip(action[6], 0.0, 1.0)
    return action
