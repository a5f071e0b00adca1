"""The WidowX 250 tabletop scene (version 4), generated as MJCF from primitives (no meshes, no
downloads).

A scene is a visual domain (table, lighting, camera, decor, bin colour and placement) plus the
graspable objects one task needs and two bins. The layout follows the paper's PyBullet WidowX
simulator rather than a real kitchen: a compact workspace (two bins beside each other near the
arm's base, the objects on the table in front of them) seen by a camera 0.4-0.5 m away that
faces the robot, so that the bins and 4-5 cm objects fill most of a 64x64 frame. Collision
geometry is boxes (objects, bins, finger pads) and one plane only, so MJX can simulate every pair;
the friction cone is pyramidal and MJX contact counts are capped through the
`max_contact_points` / `max_geom_pairs` numerics. The arm's links are visual only.

Coordinates: the robot base is the world origin on the table top (z = 0), facing +x. The camera
stands beyond the objects and looks back at the robot (along -x), so image-left is -y: the "left
bin" is the one on the image's left, at y < 0.

SCENE_VERSION is recorded in every dataset (`envs.generation`); whatever changes what a policy
sees or how the physics responds to an action must raise it.
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np

from envs import robot

# 3: the arm moves at most robot.MAX_MOTION per step; 4: the gripper switches at one threshold.
SCENE_VERSION = 4

# Physics: 5 Hz control = SUBSTEPS x TIMESTEP seconds, split into CONTROL_RAMP pieces. The actuator
# targets move linearly from the old to the new targets over the period (RAMP_FRACTIONS of the
# way after each piece), so the arm moves smoothly and a gripper toggle closes the fingers over
# the whole period; the arm trails its commanded delta by ~15% per step, like a real
# position-controlled arm.
TIMESTEP = 0.004
SUBSTEPS = 50
CONTROL_RAMP = 5
RAMP_FRACTIONS = np.arange(1, CONTROL_RAMP + 1) / CONTROL_RAMP
MAX_CONTACT_POINTS = 12  # MJX: contacts kept per collision-function group
MAX_GEOM_PAIRS = 12      # MJX: nearest geom pairs kept per collision-function group

# Objects are light (hollow plastic toys, 32-70 g: MuJoCo sums the volumes of a prism's
# overlapping boxes) and grippy, so that a closing finger pushes an object it meets off-centre
# towards the other finger instead of pinning it.
OBJECT_DENSITY = 400     # kg/m^3
OBJECT_FRICTION = "1.2 0.01 0.0002"
# Finger pads: 5 cm long and 6 cm wide (the real WidowX's are narrower): the pad width is
# what lets a grasp land 2.5 cm beside an object's centre, across the closing axis, and still
# hold it (`benchmarks/grasp_tolerance.py`).
PAD_HALF_WIDTH = 0.03
PAD_HALF_THICKNESS = 0.004
PAD_FRICTION = "1.5 0.02 0.0005"
# Contacts of objects and pads are as stiff as the time step allows (a time constant of two
# steps; MuJoCo's default is 0.02 s): softer ones let two closing pads sink millimetres into a
# light object and squeeze it out sideways, like a bar of soap.
CONTACT_SOLREF = f"{2 * TIMESTEP:g} 1"
CONTACT_SOLIMP = "0.95 0.99 0.001"
# The gripper squeezes with at most this force [N]: 10x what two pads need to hold the heaviest
# object (65 g at a friction of 1.5) and little enough that pads barely sink into it.
GRIP_FORCE = 12

# Collision bits: (contype, conaffinity). Objects touch everything; the table plane touches
# objects and fingers; bin walls touch objects only; fingers touch objects and the table.
TABLE_BITS = (1, 1)
WALL_BITS = (4, 0)
OBJECT_BITS = (2, 15)
FINGER_BITS = (8, 1)

# Image sizes the camera serves (square): powers of two up to the offscreen buffer. 128 is the
# policy's at the table's scale, as in the paper's simulator: every task object spans >= 6
# pixels already at 64 (`envs.camera`), but image BC from 100 single pick-and-place demos
# reaches 90% of episodes at 128 and 71-75% at 64 (docs/simulator.md, Calibration); the CPU
# scales train on 64 (frames downsampled when loaded) and the small sizes are for tests.
IMAGE_SIZES = (16, 32, 64, 128, 256)
DEFAULT_IMAGE_SIZE = 128


def check_image_size(image_size: int) -> int:
  """image_size if the camera serves it, else a ValueError naming the allowed sizes."""
  if image_size not in IMAGE_SIZES:
    raise ValueError(f"image size {image_size!r} is not served by the camera; allowed: "
                     f"{list(IMAGE_SIZES)}")
  return int(image_size)


@dataclasses.dataclass(frozen=True)
class Part:
  """One collision box of an object, in the object's frame: half extents (3,) [m], centre
  pos (3,) [m], turned by `euler` (3,) [rad] (MuJoCo's default x-y-z Euler angles)."""

  size: tuple[float, float, float]
  pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
  euler: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
  """A graspable object.

  name: colour + shape, as used in instructions ("red cube").
  rgba: colour. parts: collision/visual primitives. rest_height: height [m] of the object frame
  above the table when it rests upright (the grasp point is the object frame's origin, its
  centre of mass); the fingers close along the object's y axis. yaw_period: the grasp is
  symmetric under yaw turns of this many radians. radius:
  footprint radius [m] around the object frame (its farthest extent), used to keep objects apart
  and off the bin walls when placing them.
  """

  name: str
  rgba: tuple[float, float, float, float]
  parts: tuple[Part, ...]
  rest_height: float
  yaw_period: float = np.pi
  radius: float = 0.035


def _prism(apothem: float, half_length: float, sides: int, lying: bool) -> tuple[Part, ...]:
  """A regular prism with `sides` (6 or 8) faces round its axis (z, or x when lying), as the
  union of boxes turned about that axis: the look of a nut or a cylinder from boxes alone."""
  boxes = sides // 2
  half_side = apothem * np.tan(np.pi / sides)
  if lying:   # axis x; a face down, so that the faces the fingers meet are vertical
    return tuple(Part((half_length, apothem, half_side), euler=(np.pi * k / boxes, 0, 0))
                 for k in range(boxes))
  return tuple(Part((apothem, half_side, half_length), euler=(0, 0, np.pi * k / boxes))
               for k in range(boxes))


# Every object is 4-5 cm across its grasp (the fingers open to 9.6 cm), at least 4 cm in its
# smallest dimension, and meets the fingers with faces parallel to the pads wherever a grasp
# lands within issue 45's margins: a round or slanted face that a pad meets off its middle
# pushes a light object out of the grasp (spheres, capsules and upright cylinders did), so
# each one spans >= 6 pixels at 64x64 from every domain's camera and forgives those margins.
OBJECTS: dict[str, ObjectSpec] = {spec.name: spec for spec in (
    ObjectSpec("red cube", (0.85, 0.1, 0.1, 1), (Part((0.022, 0.022, 0.022)),), 0.022,
               yaw_period=np.pi / 2, radius=0.032),
    # An octagonal prism standing on end (the paper's target pair is a cylinder and a teapot).
    ObjectSpec("blue cylinder", (0.1, 0.3, 0.9, 1), _prism(0.022, 0.026, 8, lying=False), 0.026,
               yaw_period=np.pi / 4, radius=0.025),
    ObjectSpec("green nut", (0.1, 0.7, 0.2, 1), _prism(0.025, 0.02, 6, lying=False), 0.02,
               yaw_period=np.pi / 3, radius=0.029),
    ObjectSpec("yellow block", (0.95, 0.8, 0.1, 1), (Part((0.02, 0.02, 0.025)),), 0.025,
               yaw_period=np.pi / 2, radius=0.029),
    ObjectSpec("white brick", (0.92, 0.92, 0.9, 1), (Part((0.038, 0.02, 0.02)),), 0.02,
               radius=0.043),
)}


@dataclasses.dataclass(frozen=True)
class BinSpec:
  """A square bin of four wall boxes around a centre: inner_half [m] half width of the inside,
  height [m] of the walls, thickness [m] their half thickness."""

  inner_half: float = 0.065
  height: float = 0.035
  thickness: float = 0.006


BINS = ("left bin", "right bin")
BIN = BinSpec()


@dataclasses.dataclass(frozen=True)
class Domain:
  """A visual domain ("kitchen").

  table_rgba / table_checker: table colour, and an optional second colour for a checker texture.
  light_dir: (3,) direction of the key light; light_diffuse / ambient: intensities.
  camera_pos / camera_target: (3,) [m] camera position and the point it looks at; fovy [deg].
  bin_rgba: colour of both bins. bin_pos: ((x, y) of the left bin, (x, y) of the right bin) [m].
  decor: visual-only distractors as (kind, size, pos, rgba), outside the workspace; they never
  collide.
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
  bin_rgba: tuple[float, float, float, float]
  bin_pos: tuple[tuple[float, float], tuple[float, float]]
  decor: tuple[tuple[str, tuple[float, ...], tuple[float, float, float],
                     tuple[float, float, float, float]], ...] = ()


_CAM = (0.68, 0.0, 0.36)
_LOOK = (0.29, 0.0, 0.0)
_BINS = ((0.19, -0.085), (0.19, 0.085))
DOMAINS: dict[str, Domain] = {d.name: d for d in (
    Domain("simkitchen1", (0.62, 0.48, 0.32, 1), None, (0.3, -0.2, -1), 0.7, 0.35,
           _CAM, _LOOK, 42, (0.25, 0.25, 0.28, 1), _BINS),
    Domain("simkitchen2", (0.85, 0.85, 0.82, 1), (0.7, 0.7, 0.68), (-0.2, 0.3, -1), 0.6, 0.45,
           (0.67, 0.03, 0.37), (0.27, 0.005, 0.0), 41, (0.1, 0.35, 0.6, 1),
           ((0.19, -0.087), (0.195, 0.083)),
           (("box", (0.04, 0.03, 0.05), (0.17, -0.27, 0.05), (0.8, 0.1, 0.1, 1)),)),
    Domain("simkitchen3", (0.3, 0.32, 0.36, 1), None, (0.0, 0.0, -1), 0.9, 0.25,
           (0.69, -0.03, 0.35), (0.27, -0.005, 0.0), 43, (0.75, 0.55, 0.2, 1),
           ((0.195, -0.083), (0.19, 0.087)),
           (("cylinder", (0.04, 0.004), (0.13, 0.25, 0.004), (0.9, 0.9, 0.95, 1)),)),
    Domain("simkitchen4", (0.45, 0.6, 0.45, 1), (0.35, 0.5, 0.35), (0.5, 0.4, -1), 0.55, 0.5,
           (0.66, 0.02, 0.38), (0.275, 0.0, 0.0), 40, (0.6, 0.2, 0.2, 1),
           ((0.185, -0.085), (0.19, 0.085)),
           (("box", (0.06, 0.04, 0.002), (0.12, -0.26, 0.002), (0.2, 0.3, 0.8, 1)),)),
    Domain("simkitchen5", (0.7, 0.35, 0.25, 1), None, (-0.4, -0.3, -1), 0.8, 0.3,
           (0.70, -0.02, 0.35), _LOOK, 42, (0.85, 0.85, 0.85, 1),
           ((0.19, -0.086), (0.19, 0.086)),
           (("cylinder", (0.025, 0.04), (0.16, 0.27, 0.04), (0.2, 0.6, 0.3, 1)),
            ("box", (0.03, 0.03, 0.025), (0.12, -0.25, 0.025), (0.9, 0.8, 0.2, 1)))),
    Domain("simkitchen6", (0.9, 0.75, 0.55, 1), (0.75, 0.55, 0.35), (0.2, 0.5, -1), 0.65, 0.4,
           (0.68, 0.01, 0.37), (0.27, 0.01, 0.0), 41, (0.3, 0.5, 0.3, 1),
           ((0.19, -0.084), (0.195, 0.086)),
           (("sphere", (0.03,), (0.15, -0.27, 0.03), (0.6, 0.2, 0.6, 1)),)),
    # Held out of every pre-training set: blue-grey checker table, warm side light, shifted
    # camera, teal bins moved, two unfamiliar decor items.
    Domain("simkitchen7", (0.35, 0.45, 0.6, 1), (0.55, 0.6, 0.7), (-0.6, 0.2, -0.8), 0.85, 0.3,
           (0.67, -0.04, 0.38), (0.28, -0.01, 0.0), 43, (0.1, 0.55, 0.5, 1),
           ((0.2, -0.083), (0.185, 0.085)),
           (("box", (0.04, 0.015, 0.06), (0.12, 0.27, 0.06), (0.95, 0.95, 0.3, 1)),
            ("cylinder", (0.02, 0.05), (0.16, -0.27, 0.05), (0.9, 0.3, 0.1, 1)))),
)}
TRAIN_DOMAINS = ("simkitchen1", "simkitchen2", "simkitchen3", "simkitchen4", "simkitchen5",
                 "simkitchen6")
HELD_OUT_DOMAINS = ("simkitchen7",)

# Home pose of the EEF at reset: above the middle of the workspace, pointing down.
HOME_EEF_POS = np.array([0.28, 0.0, 0.12])
CAMERA_NAME = "image_0"


def check_domain(domain: str) -> str:
  if domain not in DOMAINS:
    raise ValueError(f"unknown domain {domain!r}; allowed: {sorted(DOMAINS)}")
  return domain


def check_object(name: str) -> str:
  if name not in OBJECTS:
    raise ValueError(f"unknown object {name!r}; allowed: {sorted(OBJECTS)}")
  return name


def check_bin(name: str) -> str:
  if name not in BINS:
    raise ValueError(f"unknown container {name!r}; allowed: {list(BINS)}")
  return name


@dataclasses.dataclass(frozen=True)
class SceneSpec:
  """What one model contains: a domain, objects (task objects first) and the two bins."""

  domain: str
  objects: tuple[str, ...]

  def __post_init__(self):
    check_domain(self.domain)
    for name in self.objects:
      check_object(name)
    if len(set(self.objects)) != len(self.objects) or not self.objects:
      raise ValueError(f"objects must be distinct and non-empty, got {self.objects}")

  def container_center(self, name: str) -> np.ndarray:
    """(x, y) [m] of a bin of this scene."""
    return np.asarray(DOMAINS[self.domain].bin_pos[BINS.index(check_bin(name))], float)


def _fmt(values) -> str:
  return " ".join(f"{float(v):.5g}" for v in values)


def look_at_axes(pos, target) -> np.ndarray:
  """(2, 3) the camera's right and up axes [world] for a camera at `pos` looking at `target`."""
  forward = np.asarray(target, float) - np.asarray(pos, float)
  forward /= np.linalg.norm(forward)
  right = np.cross(forward, (0.0, 0.0, 1.0))
  right /= np.linalg.norm(right)
  return np.stack([right, np.cross(right, forward)])


def _part_xml(part: Part, rgba, bits) -> str:
  contype, conaffinity = bits
  return (f'<geom type="box" size="{_fmt(part.size)}" pos="{_fmt(part.pos)}" '
          f'euler="{_fmt(part.euler)}" rgba="{_fmt(rgba)}" contype="{contype}" '
          f'conaffinity="{conaffinity}" condim="3" friction="{OBJECT_FRICTION}" '
          f'solref="{CONTACT_SOLREF}" solimp="{CONTACT_SOLIMP}" '
          f'density="{OBJECT_DENSITY}"/>')


def _bin_xml(name: str, center, rgba) -> str:
  spec = BIN
  apothem = spec.inner_half + spec.thickness
  half_length = apothem + spec.thickness
  walls = []
  for i in range(4):
    angle = np.pi / 2 * i
    pos = (np.cos(angle) * apothem, np.sin(angle) * apothem, spec.height / 2)
    walls.append(
        f'<geom type="box" size="{spec.thickness:.4g} {half_length:.4g} {spec.height / 2:.4g}" '
        f'pos="{_fmt(pos)}" euler="0 0 {angle:.5g}" rgba="{_fmt(rgba)}" '
        f'contype="{WALL_BITS[0]}" conaffinity="{WALL_BITS[1]}" condim="3"/>')
  body = name.replace(" ", "_")
  return (f'<body name="{body}" pos="{center[0]:.4g} {center[1]:.4g} 0">'
          f'<geom type="box" size="{half_length:.4g} {half_length:.4g} 0.001" pos="0 0 0.001" '
          f'rgba="{_fmt(np.asarray(rgba) * (0.8, 0.8, 0.8, 1))}" contype="0" conaffinity="0"/>'
          + "".join(walls) + "</body>")


def _arm_xml() -> str:
  """The WidowX 250 6-DoF arm; visual link geoms do not collide, the finger pads do."""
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

  # In the gripper link's frame x runs along the fingers, y is the closing axis and z the pad's
  # width; each pad's inner face sits at the finger's slide position.
  pad = (f'type="box" size="{robot.FINGER_LENGTH / 2:.4g} {PAD_HALF_THICKNESS} {PAD_HALF_WIDTH}" '
         f'rgba="0.2 0.2 0.22 1" contype="{FINGER_BITS[0]}" conaffinity="{FINGER_BITS[1]}" '
         f'condim="3" friction="{PAD_FRICTION}" solref="{CONTACT_SOLREF}" '
         f'solimp="{CONTACT_SOLIMP}" mass="0.02"')

  def finger(name, side):
    low, high = robot.FINGER_RANGE
    return (f'<body name="{name}" pos="{robot.GRIPPER_TO_FINGER_BASE:.5g} 0 0" gravcomp="1">'
            f'<joint name="{name}" type="slide" axis="0 {side} 0" range="{low} {high}" '
            f'damping="5" armature="0.01"/>'
            f'<geom {pad} pos="{robot.FINGER_LENGTH / 2:.4g} {side * PAD_HALF_THICKNESS} 0"/>'
            f'</body>')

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
                <geom type="box" size="0.02 0.05 0.015" pos="0.045 0 0" {link} mass="0.1"/>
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
    table_material = '<material name="table" texture="table" texrepeat="8 8" specular="0.1"/>'
  decor = []
  for kind, size, pos, rgba in domain.decor:
    decor.append(f'<geom type="{kind}" size="{_fmt(size)}" pos="{_fmt(pos)}" rgba="{_fmt(rgba)}" '
                 f'contype="0" conaffinity="0"/>')
  bins = [_bin_xml(name, domain.bin_pos[i], domain.bin_rgba) for i, name in enumerate(BINS)]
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
  camera_axes = look_at_axes(domain.camera_pos, domain.camera_target).ravel()
  return f"""<mujoco model="widowx250_v{SCENE_VERSION}_{spec.domain}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="pyramidal" impratio="1"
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
    <global offwidth="{max(IMAGE_SIZES)}" offheight="{max(IMAGE_SIZES)}"/>
  </visual>
  <asset>{texture}{table_material}</asset>
  <worldbody>
    <light directional="true" castshadow="false" pos="0 0 2" dir="{_fmt(light)}"
           diffuse="{_fmt([domain.light_diffuse] * 3)}"/>
    <geom name="floor" type="plane" size="2 2 0.1" pos="0 0 -0.75" rgba="0.35 0.33 0.3 1"
          contype="0" conaffinity="0"/>
    <geom name="table_top" type="plane" size="0.4 0.45 0.05" pos="0.25 0 0" material="table"
          contype="{TABLE_BITS[0]}" conaffinity="{TABLE_BITS[1]}" condim="3"/>
    <geom name="table_body" type="box" size="0.4 0.45 0.37" pos="0.25 0 -0.375" material="table"
          contype="0" conaffinity="0"/>
    <camera name="{CAMERA_NAME}" pos="{_fmt(domain.camera_pos)}" xyaxes="{_fmt(camera_axes)}"
            fovy="{domain.fovy}"/>
    {"".join(decor)}
    {_arm_xml()}
    {"".join(bins)}
    {"".join(objects)}
  </worldbody>
  <equality>
    <joint joint1="right_finger" joint2="left_finger" polycoef="0 1 0 0 0" solref="0.005 1"/>
  </equality>
  <actuator>
    {actuators}
    <position name="gripper" joint="left_finger" kp="4000" kv="60"
              ctrlrange="{finger_low} {finger_high}" forcerange="-{GRIP_FORCE} {GRIP_FORCE}"/>
  </actuator>
</mujoco>"""


@dataclasses.dataclass(frozen=True)
class SceneModel:
  """A compiled scene and the addresses the environment needs.

  model: the MjModel. arm_qpos: (6,) qpos indices of the arm joints. finger_qpos: (2,) indices
  of the finger slides. object_qpos: (K,) start index of each object's free joint (7 values:
  xyz, quaternion wxyz). object_bodies: (K,) body ids of the objects. eef_site: site id.
  home_qpos: (nq,) arm at home, objects at the origin.
  """

  spec: SceneSpec
  model: mujoco.MjModel
  arm_qpos: np.ndarray
  finger_qpos: np.ndarray
  object_qpos: np.ndarray
  object_bodies: np.ndarray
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
  object_bodies = np.array([model.body(n.replace(" ", "_")).id for n in spec.objects])
  home = model.qpos0.copy()
  home[arm_qpos] = home_joints()
  home[finger_qpos] = robot.FINGER_RANGE[1]
  return SceneModel(spec, model, arm_qpos, finger_qpos, object_qpos, object_bodies,
                    model.site("eef").id, home)
