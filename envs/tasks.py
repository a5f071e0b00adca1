"""Tasks, their success checks, and the initial states episodes start from.

A `Task` is what is asked ("put the red cube in the left bin"); a `TaskSetup` is a task placed in
a scene (domain + the objects and containers present). Success checks look only at object
positions, so they can be tested on hand-built states and shared by both physics back ends.
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np

from envs import robot
from envs import scene as scene_lib

# Where objects start: a patch of table in front of the bins (whose front walls end before
# x = 0.28 m in every domain); these bound each object's footprint, not just its centre.
SPAWN_X = (0.285, 0.415)
SPAWN_Y = (-0.135, 0.135)
# Free space kept between two objects' footprints [m]: an open finger (4.8 cm from the grasp
# centre plus its pad) never lands on the other object.
SPAWN_GAP = 0.03
EEF_START_JITTER = 0.03      # the arm starts within this many metres of the home pose (per axis)
# Objects start turned by at most this much [rad] from the yaw the gripper grasps them at from its
# home yaw (and by less than half their symmetry period: 20 degrees for the octagonal cylinder),
# so that the yaw a grasp turns to is a continuous function of what the camera sees (a cube at
# +44 and -46 degrees looks the same but would need turns 90 degrees apart).
SPAWN_YAW = np.pi / 6
INSIDE_MARGIN = 0.004        # an object's centre must be this far inside the walls [m]
RIM_CLEARANCE = 0.02         # ... and at most this far above the rim [m]


@dataclasses.dataclass(frozen=True)
class Task:
  """Move `objects[i]` into `containers[i]` for every i (one pair = pick-and-place, two =
  bin-sort). The instruction string is the task's name everywhere (datasets, configs, eval)."""

  objects: tuple[str, ...]
  containers: tuple[str, ...]

  def __post_init__(self):
    if not self.objects or len(self.objects) != len(self.containers):
      raise ValueError(f"Task needs one container per object, got {self.objects} / "
                       f"{self.containers}")
    for name in self.objects:
      scene_lib.check_object(name)
    for name in self.containers:
      scene_lib.check_bin(name)
    if len(set(self.objects)) != len(self.objects):
      raise ValueError(f"Task objects must be distinct, got {self.objects}")

  @property
  def instruction(self) -> str:
    clauses = [f"the {o} in the {c}" for o, c in zip(self.objects, self.containers)]
    return "put " + " and ".join(clauses)

  @property
  def kind(self) -> str:
    return "pick_place" if len(self.objects) == 1 else "bin_sort"

  def __str__(self) -> str:
    return self.instruction


def pick_place(obj: str, container: str) -> Task:
  return Task((obj,), (container,))


def bin_sort(left_object: str, right_object: str) -> Task:
  return Task((left_object, right_object), ("left bin", "right bin"))


def parse_task(instruction: str) -> Task:
  """Inverse of `Task.instruction` ("put the X in the Y[ and the Z in the W]")."""
  if not instruction.startswith("put the "):
    raise ValueError(f"not a task instruction: {instruction!r}")
  objects, containers = [], []
  for clause in instruction[len("put "):].split(" and "):
    try:
      obj, container = clause.removeprefix("the ").split(" in the ")
    except ValueError as error:
      raise ValueError(f"cannot parse clause {clause!r} of {instruction!r}") from error
    objects.append(obj)
    containers.append(container)
  return Task(tuple(objects), tuple(containers))


@dataclasses.dataclass(frozen=True)
class TaskSetup:
  """A task in a scene. `distractors` are extra graspable objects present in the scene."""

  task: Task
  domain: str
  distractors: tuple[str, ...] = ()

  def __post_init__(self):
    overlap = set(self.task.objects) & set(self.distractors)
    if overlap:
      raise ValueError(f"distractors {sorted(overlap)} are also task objects of {self.task}")
    self.scene  # validates domain / objects / containers

  @property
  def scene(self) -> scene_lib.SceneSpec:
    return scene_lib.SceneSpec(self.domain, self.task.objects + self.distractors)


def stable_seed(*parts) -> int:
  """A process-independent 32-bit seed from strings and ints (Python's hash() is salted)."""
  digest = hashlib.sha256("/".join(str(p) for p in parts).encode()).digest()
  return int.from_bytes(digest[:4], "little")


@dataclasses.dataclass(frozen=True)
class InitialState:
  """Where an episode starts. object_poses: (K, 3) x [m], y [m], yaw [rad] per scene object;
  eef_offset: (3,) [m] offset of the start EEF position from the home pose."""

  object_poses: np.ndarray
  eef_offset: np.ndarray


def sample_initial_state(setup: TaskSetup, rng: np.random.Generator) -> InitialState:
  """Objects placed without overlap in the spawn patch, yaw within SPAWN_YAW, jittered arm
  start."""
  names = setup.scene.objects
  poses = np.zeros((len(names), 3))
  for _ in range(1000):
    for i, name in enumerate(names):
      spec = scene_lib.OBJECTS[name]
      turn = min(SPAWN_YAW, 0.45 * spec.yaw_period)   # inside the period, never at its edge
      poses[i] = (rng.uniform(SPAWN_X[0] + spec.radius, SPAWN_X[1] - spec.radius),
                  rng.uniform(SPAWN_Y[0] + spec.radius, SPAWN_Y[1] - spec.radius),
                  rng.uniform(-turn, turn))
    if _separated(names, poses):
      break
  else:
    raise RuntimeError(f"could not place objects {names} without overlap")
  offset = rng.uniform(-EEF_START_JITTER, EEF_START_JITTER, size=3)
  return InitialState(poses, offset)


def _separated(names, poses) -> bool:
  for i in range(len(names)):
    for j in range(i):
      gap = scene_lib.OBJECTS[names[i]].radius + scene_lib.OBJECTS[names[j]].radius + SPAWN_GAP
      if np.hypot(*(poses[i, :2] - poses[j, :2])) < gap:
        return False
  return True


def initial_qpos(scene_model: scene_lib.SceneModel, state: InitialState) -> np.ndarray:
  """(nq,) qpos for an initial state: arm at home + offset, fingers open, objects at rest."""
  qpos = scene_model.home_qpos.copy()
  start = scene_lib.HOME_EEF_POS + state.eef_offset
  qpos[scene_model.arm_qpos] = robot.solve_ik(
      scene_model.home_qpos[scene_model.arm_qpos], start, np.eye(3),
      robot.IKConfig(iterations=60, damping=0.01))
  for i, name in enumerate(scene_model.spec.objects):
    x, y, yaw = state.object_poses[i]
    address = scene_model.object_qpos[i]
    qpos[address:address + 3] = (x, y, scene_lib.OBJECTS[name].rest_height + 0.001)
    qpos[address + 3:address + 7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
  return qpos


def inside_container(position: np.ndarray, setup_scene: scene_lib.SceneSpec,
                     container: str) -> np.ndarray:
  """Whether object centres (..., 3) [m] lie inside a bin of the scene (below its rim)."""
  spec = scene_lib.BIN
  center = setup_scene.container_center(container)
  delta = np.asarray(position)[..., :2] - center
  within = np.all(np.abs(delta) < spec.inner_half - INSIDE_MARGIN, axis=-1)
  height = np.asarray(position)[..., 2]
  return within & (height < spec.height + RIM_CLEARANCE) & (height > -0.01)


def objects_placed(setup: TaskSetup, object_positions: np.ndarray) -> np.ndarray:
  """Whether each task object is inside its container, given the scene objects' positions
  (..., K, 3) [m] (the task's objects first). Returns a bool array of shape (..., M) for the
  task's M object -> container moves, in order."""
  positions = np.asarray(object_positions)
  return np.stack([inside_container(positions[..., i, :], setup.scene, container)
                   for i, container in enumerate(setup.task.containers)], axis=-1)


def objects_swapped(setup: TaskSetup, object_positions: np.ndarray) -> np.ndarray:
  """Whether every task object lies, at once, inside another task object's container instead of
  its own (a sort done with its bins exchanged), given the scene objects' positions (..., K, 3)
  [m] (the task's objects first). Returns a bool array of shape (...); False throughout for a
  task whose objects share one container (a single move), which has no other to be in."""
  positions = np.asarray(object_positions)
  containers = setup.task.containers
  swapped = np.ones(positions.shape[:-2], bool)
  for i, own in enumerate(containers):
    others = sorted(set(containers) - {own})
    if not others:
      return np.zeros(positions.shape[:-2], bool)
    swapped &= np.any([inside_container(positions[..., i, :], setup.scene, other)
                       for other in others], axis=0)
  return swapped


def task_success(setup: TaskSetup, object_positions: np.ndarray) -> np.ndarray:
  """Success of the task given the scene objects' positions (..., K, 3) [m]: every task object
  is inside its container at the same time. Returns a bool array of shape (...)."""
  return objects_placed(setup, object_positions).all(axis=-1)
