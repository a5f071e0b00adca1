"""WidowX 250 6-DoF kinematics and the bridge-style end-effector controller.

Everything here is written against an array module `xp` (numpy or jax.numpy) and broadcasts over
leading batch axes, so the C MuJoCo back end calls it once with numpy for all its environments and
the MJX back end calls it under jit(vmap): both run the very same controller arithmetic.

Frames: the robot base sits at the world origin on the table top (z = 0) and faces +x. The
end-effector ("EEF") frame sits between the fingers, 0.03 m along them (their tips reach 0.02 m
below it); it is rotated so that the
gripper pointing straight down with its fingers closing along world y has roll = pitch = yaw = 0.
Orientations are extrinsic x-y-z Euler angles (R = Rz(yaw) Ry(pitch) Rx(roll)), as in bridge's
state vector.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Joint names in kinematic order, and their ranges (rad) from the wx250s specification.
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
ARM_JOINT_RANGES = np.array([
    (-3.1416, 3.1416),
    (-1.885, 1.990),
    (-2.147, 1.606),
    (-3.1416, 3.1416),
    (-1.745, 2.147),
    (-3.1416, 3.1416),
])
# Each arm joint: (axis in its body frame, offset of its body from the parent body [m]).
WAIST_HEIGHT = 0.072          # base to the waist body
SHOULDER_ABOVE_WAIST = 0.0387  # waist body to the shoulder axis: 0.1107 m above the base in total
JOINT_AXES = np.array([(0, 0, 1), (0, 1, 0), (0, 1, 0), (1, 0, 0), (0, 1, 0), (1, 0, 0)], float)
JOINT_OFFSETS = np.array([
    (0.0, 0.0, WAIST_HEIGHT),
    (0.0, 0.0, SHOULDER_ABOVE_WAIST),
    (0.04975, 0.0, 0.25),   # upper arm
    (0.175, 0.0, 0.0),      # forearm to the forearm-roll joint
    (0.075, 0.0, 0.0),      # forearm roll to the wrist-angle joint
    (0.065, 0.0, 0.0),      # wrist to the gripper link (wrist-rotate joint)
])
GRIPPER_TO_FINGER_BASE = 0.066
FINGER_LENGTH = 0.05
EEF_ALONG_FINGERS = 0.03       # the EEF point sits this far along the fingers from their base
FINGERTIP_BELOW_EEF = FINGER_LENGTH - EEF_ALONG_FINGERS
EEF_OFFSET = np.array([GRIPPER_TO_FINGER_BASE + EEF_ALONG_FINGERS, 0.0, 0.0])
# Gripper link -> EEF frame: a -90 degree turn about y makes "pointing down" the identity.
EEF_ROTATION = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
EEF_QUAT = (0.7071067811865476, 0.0, -0.7071067811865476, 0.0)  # same rotation, MuJoCo wxyz

# Fingers: each pad's inner face slides 0.010..0.048 m from the gripper centre (opening
# 0.02..0.096 m): 2.3-2.7 cm of room on each side of the 4.2-5 cm task objects along the closing
# axis, a little more than the 2 cm of grasp error along it that the scene must forgive.
FINGER_RANGE = (0.010, 0.048)
# The gripper command (1 = open) is read as a switch at one threshold, as the WidowX's is in
# bridge evaluations: below GRIPPER_THRESHOLD (0 of the normalised [-1, 1] action) the fingers
# close, otherwise they open. (Scene version 3 kept the last command between 0.25 and 0.75: a
# policy regressed by MSE often predicted a close between 0 and -0.5 normalised and never closed.)
GRIPPER_THRESHOLD = 0.5

# Control: 5 Hz, bridge action bounds, and where the controller may put the EEF.
CONTROL_HZ = 5.0
WORKSPACE_LOW = np.array([0.10, -0.30, 0.02])
WORKSPACE_HIGH = np.array([0.48, 0.30, 0.30])
# The arm's speed: a commanded delta xyz longer than MAX_MOTION is shortened to it (direction
# kept), so a command beyond it moves the EEF no faster, as in the paper's simulator, where a
# step commands up to 20 cm and the arm covers 1-1.5 cm of it. The arm then trails the command by
# ~15%: at most ~1.9 cm of motion per step.
MAX_MOTION = 0.022
TILT_LIMIT = 0.6   # |roll|, |pitch| limit of the commanded orientation [rad]
YAW_LIMIT = 2.4    # |yaw| limit of the commanded orientation [rad]


@dataclasses.dataclass(frozen=True)
class IKConfig:
  """Damped least-squares IK settings.

  iterations: Gauss-Newton steps per control step (fixed; a fori_loop under jit).
  damping: lambda of (J J^T + lambda^2 I)^-1 [m or rad].
  rotation_weight: weight of the orientation error relative to metres.
  max_joint_step: per-iteration clip on the joint update [rad].
  """

  iterations: int = 12
  damping: float = 0.03
  rotation_weight: float = 0.3
  max_joint_step: float = 0.3


def _matrix(rows, xp):
  """Nested 3x3 list of (...) arrays -> (..., 3, 3)."""
  return xp.stack([xp.stack(row, axis=-1) for row in rows], axis=-2)


def _axis_rotation(axis_index: int, angle, xp):
  """Rotation (..., 3, 3) by `angle` (...) [rad] about the x (0), y (1) or z (2) axis."""
  c, s = xp.cos(angle), xp.sin(angle)
  one, zero = xp.ones_like(angle), xp.zeros_like(angle)
  if axis_index == 0:
    rows = [[one, zero, zero], [zero, c, -s], [zero, s, c]]
  elif axis_index == 1:
    rows = [[c, zero, s], [zero, one, zero], [-s, zero, c]]
  else:
    rows = [[c, -s, zero], [s, c, zero], [zero, zero, one]]
  return _matrix(rows, xp)


def _apply(rotation, vector):
  """(..., 3, 3) times (..., 3) -> (..., 3)."""
  return (rotation @ vector[..., None])[..., 0]


def euler_to_matrix(rpy, xp=np):
  """Extrinsic x-y-z Euler angles (..., 3) [rad] -> rotation matrices (..., 3, 3) = Rz Ry Rx."""
  cr, sr = xp.cos(rpy[..., 0]), xp.sin(rpy[..., 0])
  cp, sp = xp.cos(rpy[..., 1]), xp.sin(rpy[..., 1])
  cy, sy = xp.cos(rpy[..., 2]), xp.sin(rpy[..., 2])
  return _matrix([
      [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
      [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
      [-sp, cp * sr, cp * cr]], xp)


def matrix_to_euler(rotation, xp=np):
  """Rotation matrices (..., 3, 3) -> extrinsic x-y-z Euler angles (..., 3) (roll, pitch, yaw)."""
  pitch = xp.arcsin(xp.clip(-rotation[..., 2, 0], -1.0, 1.0))
  roll = xp.arctan2(rotation[..., 2, 1], rotation[..., 2, 2])
  yaw = xp.arctan2(rotation[..., 1, 0], rotation[..., 0, 0])
  return xp.stack([roll, pitch, yaw], axis=-1)


_AXIS_INDEX = tuple(int(np.argmax(axis)) for axis in JOINT_AXES)


def forward_kinematics(joints, xp=np):
  """Arm joint angles (..., 6) [rad] -> (joint_positions (..., 6, 3), joint_axes (..., 6, 3),
  eef_pos (..., 3), eef_rot (..., 3, 3)), all in the world frame [m]."""
  batch = joints.shape[:-1]
  rotation = xp.broadcast_to(xp.eye(3), batch + (3, 3))
  position = xp.zeros(batch + (3,))
  positions, axes = [], []
  for i in range(6):
    position = position + rotation @ xp.asarray(JOINT_OFFSETS[i])
    positions.append(position)
    axes.append(rotation[..., :, _AXIS_INDEX[i]])   # the joint axis is a column of the frame
    rotation = rotation @ _axis_rotation(_AXIS_INDEX[i], joints[..., i], xp)
  eef_pos = position + rotation @ xp.asarray(EEF_OFFSET)
  eef_rot = rotation @ xp.asarray(EEF_ROTATION)
  return xp.stack(positions, axis=-2), xp.stack(axes, axis=-2), eef_pos, eef_rot


def eef_pose(joints, xp=np):
  """Arm joints (..., 6) -> (eef_pos (..., 3) [m], eef_rpy (..., 3) [rad])."""
  _, _, pos, rot = forward_kinematics(joints, xp)
  return pos, matrix_to_euler(rot, xp)


def solve_ik(joints, target_pos, target_rot, config: IKConfig = IKConfig(), xp=np):
  """Damped least-squares IK from `joints` (..., 6) toward target poses.

  target_pos: (..., 3) [m]; target_rot: (..., 3, 3). Returns joint angles (..., 6) clipped to the
  joint ranges. Batched over the leading axes (numpy needs no vmap, and one call serves all
  environments of the C back end).
  """
  low, high = xp.asarray(ARM_JOINT_RANGES[:, 0]), xp.asarray(ARM_JOINT_RANGES[:, 1])
  weights = xp.asarray([1.0, 1.0, 1.0] + [config.rotation_weight] * 3)
  regulariser = (config.damping ** 2) * xp.eye(6)

  def iteration(_, joints):
    joint_pos, joint_axes, pos, rot = forward_kinematics(joints, xp)
    position_error = target_pos - pos
    # Small-angle orientation error: 0.5 * sum_i (r_i x r_target_i) over the frames' columns.
    columns, target_columns = xp.swapaxes(rot, -1, -2), xp.swapaxes(target_rot, -1, -2)
    rotation_error = 0.5 * xp.sum(xp.cross(columns, target_columns), axis=-2)
    error = xp.concatenate([position_error, rotation_error], axis=-1) * weights
    linear = xp.cross(joint_axes, pos[..., None, :] - joint_pos)   # (..., 6 joints, 3)
    # Weighted geometric Jacobian (..., 6 task rows, 6 joints).
    jacobian = xp.swapaxes(xp.concatenate([linear, joint_axes], axis=-1), -1, -2)
    jacobian = jacobian * weights[:, None]
    gram = jacobian @ xp.swapaxes(jacobian, -1, -2) + regulariser
    step = _apply(xp.swapaxes(jacobian, -1, -2), xp.linalg.solve(gram, error[..., None])[..., 0])
    step = xp.clip(step, -config.max_joint_step, config.max_joint_step)
    return xp.clip(joints + step, low, high)

  if xp is np:
    for i in range(config.iterations):
      joints = iteration(i, joints)
    return joints
  import jax  # a rolled loop keeps the MJX step's compile time down
  return jax.lax.fori_loop(0, config.iterations, iteration, joints)


def command_pose(eef_pos, eef_rpy, raw_action, xp=np):
  """Bridge actions (..., 7) -> the commanded EEF poses (target_pos (..., 3), target_rot
  (..., 3, 3)).

  The deltas are applied to the measured pose (delta xyz in the world frame, shortened to
  MAX_MOTION; delta roll/pitch/yaw added to the Euler angles), then clipped to the workspace and
  to the tilt/yaw limits.
  """
  delta = raw_action[..., :3]
  length = xp.sqrt(xp.sum(delta * delta, axis=-1, keepdims=True))
  delta = delta * xp.minimum(1.0, MAX_MOTION / xp.maximum(length, 1e-9))
  target_pos = xp.clip(eef_pos + delta, xp.asarray(WORKSPACE_LOW), xp.asarray(WORKSPACE_HIGH))
  limits = xp.asarray([TILT_LIMIT, TILT_LIMIT, YAW_LIMIT])
  target_rpy = xp.clip(eef_rpy + raw_action[..., 3:6], -limits, limits)
  return target_pos, euler_to_matrix(target_rpy, xp)


def finger_target(gripper_command, xp=np):
  """Gripper command (..., 1 = open) -> the finger slide target (...) [m]: closed below
  GRIPPER_THRESHOLD, else open."""
  closed, opened = FINGER_RANGE
  return xp.where(gripper_command < GRIPPER_THRESHOLD, closed, opened)


def gripper_opening(finger_position):
  """Finger slide position [m] -> bridge-style gripper opening in [0, 1] (1 = fully open)."""
  return (finger_position - FINGER_RANGE[0]) / (FINGER_RANGE[1] - FINGER_RANGE[0])


def controller_targets(joints, raw_action, ik_config: IKConfig = IKConfig(), xp=np):
  """One 5 Hz control step: measured arm joints (..., 6) and raw bridge actions (..., 7) ->
  actuator targets (..., 7) = six arm joint angles [rad] and the finger slide target [m]."""
  pos, rpy = eef_pose(joints, xp)
  target_pos, target_rot = command_pose(pos, rpy, raw_action, xp)
  arm = solve_ik(joints, target_pos, target_rot, ik_config, xp)
  fingers = finger_target(raw_action[..., 6], xp)
  return xp.concatenate([arm, fingers[..., None]], axis=-1)
