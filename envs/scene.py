"""The WidowX 250 tabletop scene, generated as MJCF from primitives (no meshes, no downloads).

A scene is a visual domain (table, lighting, camera, decor, bin colour and placement) plus the
graspable objects and the containers one task needs. Collision geometry is boxes, capsules, spheres
and one plane only, so MJX can simulate every pair; the friction cone is pyramidal and MJX contact
counts are capped through the `max_contact_points` / `max_geom_pairs` numerics.

Coordinates: the robot base is the world origin on the table top (z = 0), facing +x; the camera
looks along +x from behind the robot's shoulder, so image-left is +y (the "left" bin).
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np

from envs import robot

# Physics: 5 Hz control = SUBSTEPS x TIMESTEP seconds, split into CONTROL_RAMP pieces. The actuator
# targets move linearly from the old to the new targets over the period (RAMP_FRACTIONS of the
# way after each piece), so the arm moves smoothly; it trails its commanded delta by ~15% per
# step, like a real position-controlled arm. (Reaching the target earlier in the period made
# the hand jerkier and grasps of flat objects less reliable.)
TIMESTEP = 0.004
SUBSTEPS = 50
CONTROL_RAMP = 5
RAMP_FRACTIONS = np.arange(1, CONTROL_RAMP + 1) / CONTROL_RAMP
MAX_CONTACT_POINTS = 12  # MJX: contacts kept per collision-function group
MAX_GEOM_PAIRS = 12      # MJX: nearest geom pairs kept per collision-function group

OBJECT_DENSITY = 400     # kg/m^3 (hollow plastic toys): objects of 18-76 g

# Collision bits: (contype, conaffinity). Objects touch everything; the table plane touches
# objects and fingers; bin walls touch objects only; fingers touch objects and the table.
TABLE_BITS = (1, 1)
WALL_BITS = (4, 0)
OBJECT_BITS = (2, 15)
FINGER_BITS = (8, 1)


@dataclasses.dataclass(frozen=True)
class Part:
  """One collision primitive of an object, in the object's frame.

  kind: "box" (size = half extents), "sphere" (size = (radius,)), "capsule" (size = (radius,
  half length), axis along `axis`). pos: (3,) [m].
  """

  kind: str
  size: tuple[float, ...]
  pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
  axis: tuple[float, float, float] = (0.0, 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
  """A graspable object.

  name: colour + shape, as used in instructions ("red cube").
  rgba: colour. parts: collision/visual primitives. rest_height: height [m] of the object frame
  above the table when it rests upright. grasp_offset: (x, y, z) [m] of the grasp point in the
  object frame (near the centre of mass: mass and inertia come from the parts at a density of
  OBJECT_DENSITY). grasp_yaw: yaw [rad] of the fingers' closing axis relative to the object's y
  axis.
  yaw_period: the grasp is symmetric under yaw turns of this many radians. radius: footprint
  radius [m] around the object frame (its farthest extent), used to keep objects apart and off
  the container walls when placing them.
  """

  name: str
  rgba: tuple[float, float, float, float]
  parts: tuple[Part, ...]
  rest_height: float
  grasp_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
  grasp_yaw: float = 0.0
  yaw_period: float = np.pi
  radius: float = 0.04


OBJECTS: dict[str, ObjectSpec] = {spec.name: spec for spec in (
    ObjectSpec("red cube", (0.85, 0.1, 0.1, 1), (Part("box", (0.02, 0.02, 0.02)),), 0.02,
               yaw_period=np.pi / 2, radius=0.03),
    ObjectSpec("green ball", (0.1, 0.7, 0.2, 1), (Part("sphere", (0.022,)),), 0.022,
               yaw_period=np.pi / 2, radius=0.03),
    ObjectSpec("blue capsule", (0.1, 0.25, 0.85, 1),
               (Part("capsule", (0.017, 0.028), axis=(1, 0, 0)),), 0.017, radius=0.05),
    ObjectSpec("yellow block", (0.95, 0.85, 0.1, 1), (Part("box", (0.017, 0.017, 0.03)),), 0.03,
               yaw_period=np.pi / 2, radius=0.03),
    ObjectSpec("purple dumbbell", (0.55, 0.15, 0.7, 1),
               (Part("capsule", (0.017, 0.03), axis=(1, 0, 0)),
                Part("sphere", (0.024,), pos=(-0.045, 0, 0.007)),
                Part("sphere", (0.024,), pos=(0.045, 0, 0.007))), 0.017, radius=0.07),
    # A stepped tower, grasped by its narrow top block (an off-centre grasp of a flat cross
    # dropped it too often).
    ObjectSpec("orange tower", (1.0, 0.5, 0.05, 1),
               (Part("box", (0.03, 0.03, 0.01)),
                Part("box", (0.017, 0.017, 0.02), pos=(0, 0, 0.03))),
               0.01, grasp_offset=(0.0, 0.0, 0.032), yaw_period=np.pi / 2, radius=0.045),
    # Flat-sided body under a round cap: flat fingers hold boxes reliably, round sides roll out.
    ObjectSpec("cyan bottle", (0.1, 0.8, 0.85, 1),
               (Part("box", (0.018, 0.018, 0.03)), Part("sphere", (0.013,), pos=(0, 0, 0.036))),
               0.03, yaw_period=np.pi / 2, radius=0.03),
    ObjectSpec("white brick", (0.92, 0.92, 0.9, 1), (Part("box", (0.042, 0.018, 0.018)),), 0.018,
               radius=0.05),
    ObjectSpec("pink l-block", (1.0, 0.45, 0.7, 1),
               (Part("box", (0.035, 0.017, 0.017), pos=(0.018, 0, 0)),
                Part("box", (0.017, 0.03, 0.017), pos=(0, 0.047, 0))), 0.017,
               grasp_offset=(0.03, 0.0, 0.0), yaw_period=2 * np.pi, radius=0.08),
    ObjectSpec("brown t-block", (0.5, 0.3, 0.12, 1),
               (Part("box", (0.017, 0.05, 0.017)),
                Part("box", (0.03, 0.017, 0.017), pos=(-0.047, 0, 0))), 0.017,
               grasp_offset=(-0.037, 0.0, 0.0), yaw_period=2 * np.pi, radius=0.08),
)}


@dataclasses.dataclass(frozen=True)
class ContainerSpec:
  """A container built from wall boxes around a centre.

  walls: number of wall boxes on a regular polygon (4 = square bin). inner_half: half width [m]
  of the inside (apothem of the polygon). height: wall height [m]. thickness: wall half thickness.
  """

  name: str
  walls: int
  inner_half: float
  height: float
  thickness: float = 0.006


CONTAINERS: dict[str, ContainerSpec] = {spec.name: spec for spec in (
    ContainerSpec("left bin", 4, 0.075, 0.05),
    ContainerSpec("right bin", 4, 0.075, 0.05),
    ContainerSpec("pot", 8, 0.065, 0.07),
    ContainerSpec("basket", 6, 0.07, 0.04),
)}


@dataclasses.dataclass(frozen=True)
class Domain:
  """A visual domain ("kitchen").

  table_rgba / table_checker: table colour, and an optional second colour for a checker texture.
  light_dir: (3,) direction of the key light; light_diffuse / ambient: intensities.
  camera_pos / camera_target: (3,) [m] camera position and the point it looks at; fovy [deg].
  container_rgba: colour of both containers. slot_pos: ((x, y) of the left slot, (x, y) of the
  right slot) [m]; a scene's two containers stand there.
  decor: visual-only distractors as (kind, size, pos, rgba); they never collide.
  """

  name: str
  table_rgba: tuple[float, float, float, float]
  table_checker: tuple[float, float, float] | None
  light_dir: tuple[float, float, float]
  light_diffuse: float
  ambient: float
  camera_pos: tuple[float, float, float]
  camera_target: tuple[float, float, float]
  fovy: float
  container_rgba: tuple[float, float, float, float]
  slot_pos: tuple[tuple[float, float], tuple[float, float]]
  decor: tuple[tuple[str, tuple[float, ...], tuple[float, float, float],
                     tuple[float, float, float, float]], ...] = ()


_CAM = (-0.12, 0.28, 0.76)
_LOOK = (0.32, -0.04, 0.0)
DOMAINS: dict[str, Domain] = {d.name: d for d in (
    Domain("simkitchen1", (0.62, 0.48, 0.32, 1), None, (0.3, -0.2, -1), 0.7, 0.35,
           _CAM, _LOOK, 45, (0.25, 0.25, 0.28, 1), ((0.31, 0.20), (0.31, -0.20))),
    Domain("simkitchen2", (0.85, 0.85, 0.82, 1), (0.7, 0.7, 0.68), (-0.2, 0.3, -1), 0.6, 0.45,
           (-0.10, 0.30, 0.74), _LOOK, 44, (0.1, 0.35, 0.6, 1), ((0.30, 0.21), (0.32, -0.19)),
           (("box", (0.05, 0.04, 0.06), (0.55, 0.3, 0.06), (0.8, 0.1, 0.1, 1)),)),
    Domain("simkitchen3", (0.3, 0.32, 0.36, 1), None, (0.0, 0.0, -1), 0.9, 0.25,
           (-0.15, 0.25, 0.78), (0.33, -0.02, 0.0), 47, (0.75, 0.55, 0.2, 1),
           ((0.32, 0.19), (0.30, -0.21)),
           (("cylinder", (0.05, 0.005), (0.52, -0.05, 0.005), (0.9, 0.9, 0.95, 1)),)),
    Domain("simkitchen4", (0.45, 0.6, 0.45, 1), (0.35, 0.5, 0.35), (0.5, 0.4, -1), 0.55, 0.5,
           (-0.11, 0.26, 0.79), (0.31, -0.06, 0.0), 43, (0.6, 0.2, 0.2, 1),
           ((0.30, 0.20), (0.31, -0.20)),
           (("box", (0.08, 0.05, 0.002), (0.15, -0.3, 0.002), (0.2, 0.3, 0.8, 1)),)),
    Domain("simkitchen5", (0.7, 0.35, 0.25, 1), None, (-0.4, -0.3, -1), 0.8, 0.3,
           (-0.14, 0.31, 0.73), _LOOK, 45, (0.85, 0.85, 0.85, 1), ((0.33, 0.20), (0.31, -0.19)),
           (("cylinder", (0.03, 0.05), (0.56, 0.15, 0.05), (0.2, 0.6, 0.3, 1)),
            ("box", (0.04, 0.04, 0.03), (0.5, -0.3, 0.03), (0.9, 0.8, 0.2, 1)))),
    Domain("simkitchen6", (0.9, 0.75, 0.55, 1), (0.75, 0.55, 0.35), (0.2, 0.5, -1), 0.65, 0.4,
           (-0.13, 0.27, 0.77), (0.32, -0.03, 0.0), 46, (0.3, 0.5, 0.3, 1),
           ((0.31, 0.21), (0.32, -0.20)),
           (("sphere", (0.04,), (0.55, -0.22, 0.04), (0.6, 0.2, 0.6, 1)),)),
    # Held out of every pre-training set: blue-grey checker table, warm side light, shifted
    # camera, teal containers moved back, two unfamiliar decor items.
    Domain("simkitchen7", (0.35, 0.45, 0.6, 1), (0.55, 0.6, 0.7), (-0.6, 0.2, -0.8), 0.85, 0.3,
           (-0.06, 0.34, 0.72), (0.34, -0.05, 0.0), 48, (0.1, 0.55, 0.5, 1),
           ((0.34, 0.19), (0.33, -0.19)),
           (("box", (0.06, 0.02, 0.08), (0.58, 0.05, 0.08), (0.95, 0.95, 0.3, 1)),
            ("cylinder", (0.025, 0.06), (0.18, 0.3, 0.06), (0.9, 0.3, 0.1, 1)))),
)}
TRAIN_DOMAINS = ("simkitchen1", "simkitchen2", "simkitchen3", "simkitchen4", "simkitchen5",
                 "simkitchen6")
HELD_OUT_DOMAINS = ("simkitchen7",)

# Home pose of the EEF at reset: above the middle of the table, pointing down.
HOME_EEF_POS = np.array([0.2, 0.0, 0.2])
CAMERA_NAME = "image_0"


@dataclasses.dataclass(frozen=True)
class SceneSpec:
  """What one model contains: a domain, objects (task objects first) and a container per slot."""

  domain: str
  objects: tuple[str, ...]
  containers: tuple[str, str] = ("left bin", "right bin")

  def __post_init__(self):
    if self.domain not in DOMAINS:
      raise ValueError(f"unknown domain {self.domain!r}; known: {sorted(DOMAINS)}")
    for name in self.objects:
      if name not in OBJECTS:
        raise ValueError(f"unknown object {name!r}; known: {sorted(OBJECTS)}")
    if len(set(self.objects)) != len(self.objects) or not self.objects:
      raise ValueError(f"objects must be distinct and non-empty, got {self.objects}")
    if len(self.containers) != 2 or any(c not in CONTAINERS for c in self.containers):
      raise ValueError(f"containers must name two of {sorted(CONTAINERS)}, got {self.containers}")

  def container_center(self, name: str) -> np.ndarray:
    """(x, y) [m] of a container of this scene."""
    if name not in self.containers:
      raise ValueError(f"container {name!r} is not in scene {self}")
    return np.asarray(DOMAINS[self.domain].slot_pos[self.containers.index(name)], float)


def _fmt(values) -> str:
  return " ".join(f"{float(v):.5g}" for v in values)


def _look_at_axes(pos, target) -> str:
  forward = np.asarray(target, float) - np.asarray(pos, float)
  forward /= np.linalg.norm(forward)
  right = np.cross(forward, (0.0, 0.0, 1.0))
  right /= np.linalg.norm(right)
  up = np.cross(right, forward)
  return _fmt(np.concatenate([right, up]))


def _part_xml(part: Part, rgba, bits) -> str:
  contype, conaffinity = bits
  common = (f'rgba="{_fmt(rgba)}" contype="{contype}" conaffinity="{conaffinity}" '
            f'condim="3" friction="1.2 0.01 0.0002" density="{OBJECT_DENSITY}"')
  if part.kind == "box":
    return f'<geom type="box" size="{_fmt(part.size)}" pos="{_fmt(part.pos)}" {common}/>'
  if part.kind == "sphere":
    return f'<geom type="sphere" size="{_fmt(part.size)}" pos="{_fmt(part.pos)}" {common}/>'
  if part.kind == "capsule":
    radius, half = part.size
    axis = np.asarray(part.axis, float) * half
    start, end = np.asarray(part.pos) - axis, np.asarray(part.pos) + axis
    return f'<geom type="capsule" size="{radius:.5g}" fromto="{_fmt(start)} {_fmt(end)}" {common}/>'
  raise ValueError(f"unknown part kind {part.kind!r}")


def _container_xml(spec: ContainerSpec, center, rgba) -> str:
  walls = []
  # Regular polygon of wall boxes; the apothem is the inner half width plus the wall thickness.
  apothem = spec.inner_half + spec.thickness
  half_length = apothem * np.tan(np.pi / spec.walls) + spec.thickness
  for i in range(spec.walls):
    angle = 2 * np.pi * i / spec.walls
    pos = (np.cos(angle) * apothem, np.sin(angle) * apothem, spec.height / 2)
    walls.append(
        f'<geom type="box" size="{spec.thickness:.4g} {half_length:.4g} {spec.height / 2:.4g}" '
        f'pos="{_fmt(pos)}" euler="0 0 {angle:.5g}" rgba="{_fmt(rgba)}" '
        f'contype="{WALL_BITS[0]}" conaffinity="{WALL_BITS[1]}" condim="3"/>')
  floor_half = apothem + spec.thickness
  name = spec.name.replace(" ", "_")
  return (f'<body name="{name}" pos="{center[0]:.4g} {center[1]:.4g} 0">'
          f'<geom type="box" size="{floor_half:.4g} {floor_half:.4g} 0.001" pos="0 0 0.001" '
          f'rgba="{_fmt(np.asarray(rgba) * (0.8, 0.8, 0.8, 1))}" contype="0" conaffinity="0"/>'
          + "".join(walls) + "</body>")


def _arm_xml() -> str:
  """The WidowX 250 6-DoF arm; visual link geoms do not collide, the gripper fingers do."""
  link = 'rgba="0.12 0.12 0.13 1" contype="0" conaffinity="0"'
  off = robot.JOINT_OFFSETS
  names = robot.ARM_JOINTS
  ranges = robot.ARM_JOINT_RANGES
  axes = robot.JOINT_AXES

  def joint(i):
    return (f'<joint name="{names[i]}" axis="{_fmt(axes[i])}" range="{_fmt(ranges[i])}" '
            f'damping="2" armature="0.02"/>')

  def capsule(radius, end, mass):
    return (f'<geom type="capsule" size="{radius}" fromto="0 0 0 {end[0]:.5g} 0 {end[2]:.5g}" '
            f'{link} mass="{mass}"/>')

  def finger(name, side):
    low, high = robot.FINGER_RANGE
    return (f'<body name="{name}" pos="{robot.GRIPPER_TO_FINGER_BASE:.5g} 0 0" gravcomp="1">'
            f'<joint name="{name}" type="slide" axis="0 {side} 0" range="{low} {high}" '
            f'damping="5" armature="0.01"/>'
            f'<geom {pad} pos="{robot.FINGER_LENGTH / 2:.4g} {side * 0.005} 0"/></body>')

  pad = (f'type="box" size="{robot.FINGER_LENGTH / 2:.4g} 0.005 0.01" rgba="0.2 0.2 0.22 1" '
         f'contype="{FINGER_BITS[0]}" conaffinity="{FINGER_BITS[1]}" condim="3" '
         f'friction="1.5 0.02 0.0005" mass="0.02"')
  return f"""
  <body name="base" pos="0 0 0">
    <geom type="box" size="0.06 0.06 0.036" pos="0 0 0.036" {link}/>
    <body name="shoulder_link" pos="{_fmt(off[0])}" gravcomp="1">
      {joint(0)}
      <geom type="box" size="0.04 0.04 0.02" {link} mass="0.3"/>
      <body name="upper_arm_link" pos="{_fmt(off[1])}" gravcomp="1">
        {joint(1)}
        {capsule(0.02, off[2], 0.3)}
        <body name="upper_forearm_link" pos="{_fmt(off[2])}" gravcomp="1">
          {joint(2)}
          {capsule(0.018, off[3], 0.2)}
          <body name="lower_forearm_link" pos="{_fmt(off[3])}" gravcomp="1">
            {joint(3)}
            {capsule(0.016, off[4], 0.1)}
            <body name="wrist_link" pos="{_fmt(off[4])}" gravcomp="1">
              {joint(4)}
              {capsule(0.015, off[5], 0.1)}
              <body name="gripper_link" pos="{_fmt(off[5])}" gravcomp="1">
                {joint(5)}
                <geom type="box" size="0.02 0.035 0.015" pos="0.045 0 0" {link} mass="0.1"/>
                <site name="eef" pos="{_fmt(robot.EEF_OFFSET)}" quat="{_fmt(robot.EEF_QUAT)}"
                      size="0.005"/>
                {finger("left_finger", 1)}
                {finger("right_finger", -1)}
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </body>"""


def scene_xml(spec: SceneSpec) -> str:
  """The MJCF text of a scene."""
  domain = DOMAINS[spec.domain]
  if domain.table_checker is None:
    texture = ""
    table_material = f'<material name="table" rgba="{_fmt(domain.table_rgba)}" specular="0.1"/>'
  else:
    texture = (f'<texture name="table" type="2d" builtin="checker" width="64" height="64" '
               f'rgb1="{_fmt(domain.table_rgba[:3])}" rgb2="{_fmt(domain.table_checker)}"/>')
    table_material = '<material name="table" texture="table" texrepeat="6 6" specular="0.1"/>'
  decor = []
  for kind, size, pos, rgba in domain.decor:
    decor.append(f'<geom type="{kind}" size="{_fmt(size)}" pos="{_fmt(pos)}" rgba="{_fmt(rgba)}" '
                 f'contype="0" conaffinity="0"/>')
  containers = [
      _container_xml(CONTAINERS[name], domain.slot_pos[i], domain.container_rgba)
      for i, name in enumerate(spec.containers)]
  objects = []
  for name in spec.objects:
    obj = OBJECTS[name]
    parts = "".join(_part_xml(p, obj.rgba, OBJECT_BITS) for p in obj.parts)
    body = name.replace(" ", "_")
    objects.append(
        f'<body name="{body}" pos="0 0 {obj.rest_height:.4g}"><freejoint name="{body}"/>'
        f"{parts}</body>")
  light = np.asarray(domain.light_dir, float)
  actuators = "".join(
      f'<position name="{j}" joint="{j}" kp="{kp}" kv="{kv}" ctrlrange="{_fmt(r)}"/>'
      for j, r, kp, kv in zip(robot.ARM_JOINTS, robot.ARM_JOINT_RANGES,
                              (400, 600, 500, 150, 150, 100), (20, 30, 25, 6, 6, 4)))
  finger_low, finger_high = robot.FINGER_RANGE
  return f"""<mujoco model="widowx250_{spec.domain}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="pyramidal" impratio="5"
          iterations="8" ls_iterations="8"/>
  <size memory="4M"/>
  <custom>
    <numeric name="max_contact_points" data="{MAX_CONTACT_POINTS}"/>
    <numeric name="max_geom_pairs" data="{MAX_GEOM_PAIRS}"/>
  </custom>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="{domain.ambient:.3g} {domain.ambient:.3g} {domain.ambient:.3g}"
               diffuse="0.25 0.25 0.25" specular="0 0 0"/>
    <global offwidth="256" offheight="256"/>
  </visual>
  <asset>{texture}{table_material}</asset>
  <worldbody>
    <light directional="true" castshadow="false" pos="0 0 2" dir="{_fmt(light)}"
           diffuse="{_fmt([domain.light_diffuse] * 3)}"/>
    <geom name="floor" type="plane" size="2 2 0.1" pos="0 0 -0.75" rgba="0.35 0.33 0.3 1"
          contype="0" conaffinity="0"/>
    <geom name="table_top" type="plane" size="0.45 0.5 0.05" pos="0.3 0 0" material="table"
          contype="{TABLE_BITS[0]}" conaffinity="{TABLE_BITS[1]}" condim="3"/>
    <geom name="table_body" type="box" size="0.45 0.5 0.37" pos="0.3 0 -0.375" material="table"
          contype="0" conaffinity="0"/>
    <camera name="{CAMERA_NAME}" pos="{_fmt(domain.camera_pos)}"
            xyaxes="{_look_at_axes(domain.camera_pos, domain.camera_target)}" fovy="{domain.fovy}"/>
    {"".join(decor)}
    {_arm_xml()}
    {"".join(containers)}
    {"".join(objects)}
  </worldbody>
  <equality>
    <joint joint1="right_finger" joint2="left_finger" polycoef="0 1 0 0 0" solref="0.005 1"/>
  </equality>
  <actuator>
    {actuators}
    <position name="gripper" joint="left_finger" kp="4000" kv="60"
              ctrlrange="{finger_low} {finger_high}" forcerange="-12 12"/>
  </actuator>
</mujoco>"""


@dataclasses.dataclass(frozen=True)
class SceneModel:
  """A compiled scene and the addresses the environment needs.

  model: the MjModel. arm_qpos: (6,) qpos indices of the arm joints. finger_qpos: (2,) indices
  of the finger slides. object_qpos: (K,) start index of each object's free joint (7 values:
  xyz, quaternion wxyz). eef_site: site id. home_qpos: (nq,) arm at home, objects at the origin.
  """

  spec: SceneSpec
  model: mujoco.MjModel
  arm_qpos: np.ndarray
  finger_qpos: np.ndarray
  object_qpos: np.ndarray
  eef_site: int
  home_qpos: np.ndarray


def home_joints() -> np.ndarray:
  """Arm joints (6,) [rad] that put the EEF at HOME_EEF_POS pointing down."""
  start = np.array([0.0, -0.3, 0.6, 0.0, 1.2, 0.0])
  config = robot.IKConfig(iterations=200, damping=0.01)
  return robot.solve_ik(start, HOME_EEF_POS, np.eye(3), config)


@functools.lru_cache(maxsize=64)
def load_scene(spec: SceneSpec) -> SceneModel:
  """Compiles (and caches) the model of a scene."""
  model = mujoco.MjModel.from_xml_string(scene_xml(spec))
  arm_qpos = np.array([model.jnt_qposadr[model.joint(j).id] for j in robot.ARM_JOINTS])
  finger_qpos = np.array([model.jnt_qposadr[model.joint(j).id]
                          for j in ("left_finger", "right_finger")])
  object_qpos = np.array([model.jnt_qposadr[model.joint(n.replace(" ", "_")).id]
                          for n in spec.objects])
  home = model.qpos0.copy()
  home[arm_qpos] = home_joints()
  home[finger_qpos] = robot.FINGER_RANGE[1]
  return SceneModel(spec, model, arm_qpos, finger_qpos, object_qpos,
                    model.site("eef").id, home)
