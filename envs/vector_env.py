"""A vectorised WidowX environment over N copies of one task setup, with two physics back ends.

Both back ends hold N physics states and advance them by one 5 Hz control step per `step`: the
bridge action is turned into actuator targets by `robot.controller_targets` (the same arithmetic in
numpy and jax.numpy), and the actuator targets are ramped over `scene.CONTROL_RAMP` pieces of
`scene.SUBSTEPS / CONTROL_RAMP` physics substeps each (`scene.RAMP_FRACTIONS`). Everything the
caller sees (images, the 7-D state, success) is computed from qpos, so the two back ends differ
only in their physics.

  * "mujoco": C MuJoCo, one MjData per environment, physics spread over a thread pool (MuJoCo
    releases the GIL inside mj_step). The reference.
  * "mjx": MuJoCo XLA, one jit(vmap(step)) over all environments (CPU or GPU). Rendering reads
    qpos back to the host and uses the same `mujoco.Renderer`.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import os

import mujoco
import numpy as np

from envs import robot
from envs import scene as scene_lib
from envs import tasks as tasks_lib

BACKENDS = ("mujoco", "mjx")
SETTLE_STEPS = 1   # zero-action control steps run at reset so that objects come to rest
_HOLD_OPEN = np.array([0, 0, 0, 0, 0, 0, 1.0])   # the settling action: stay, gripper open


@dataclasses.dataclass
class Observation:
  """What a policy and a demonstrator see, batched over N environments.

  images: (N, H, W, 3) uint8 from the fixed camera, or None when rendering is off.
  states: (N, 7) float32, EEF xyz [m], roll/pitch/yaw [rad], gripper opening in [0, 1].
  object_poses: (N, K, 7) float64, privileged object positions [m] and wxyz quaternions (for the
    scripted demonstrators and success checks; policies must not use them).
  """

  images: np.ndarray | None
  states: np.ndarray
  object_poses: np.ndarray


def states_from_qpos(scene_model: scene_lib.SceneModel, qpos: np.ndarray) -> np.ndarray:
  """(N, nq) qpos -> (N, 7) float32 bridge states."""
  states = np.zeros((qpos.shape[0], 7), np.float32)
  states[:, :3], states[:, 3:6] = robot.eef_pose(qpos[:, scene_model.arm_qpos])
  states[:, 6] = robot.gripper_opening(qpos[:, scene_model.finger_qpos[0]])
  return states


def object_poses_from_qpos(scene_model: scene_lib.SceneModel, qpos: np.ndarray) -> np.ndarray:
  """(N, nq) qpos -> (N, K, 7) object positions and quaternions."""
  index = scene_model.object_qpos[:, None] + np.arange(7)[None, :]
  return qpos[:, index]


class Renderer:
  """Renders the fixed camera for any qpos of a scene (one GL context, reused).

  Uses MUJOCO_GL (egl by default here; osmesa also works); shadows and multisampling are off in
  the model for speed.
  """

  def __init__(self, scene_model: scene_lib.SceneModel, image_size: int):
    scene_lib.check_image_size(image_size)
    self._model = scene_model.model
    self._data = mujoco.MjData(self._model)
    self._renderer = mujoco.Renderer(self._model, image_size, image_size)
    self.image_size = image_size

  def render(self, qpos: np.ndarray) -> np.ndarray:
    """(N, nq) -> (N, H, W, 3) uint8."""
    images = np.empty((qpos.shape[0], self.image_size, self.image_size, 3), np.uint8)
    for i in range(qpos.shape[0]):
      self._data.qpos[:] = qpos[i]
      mujoco.mj_kinematics(self._model, self._data)
      mujoco.mj_camlight(self._model, self._data)
      self._renderer.update_scene(self._data, scene_lib.CAMERA_NAME)
      images[i] = self._renderer.render()
    return images

  def close(self):
    self._renderer.close()


class MujocoPhysics:
  """C MuJoCo physics for N environments (threads over environments)."""

  def __init__(self, scene_model: scene_lib.SceneModel, num_envs: int, threads: int | None = None):
    self._scene = scene_model
    self._datas = [mujoco.MjData(scene_model.model) for _ in range(num_envs)]
    self._threads = threads if threads is not None else min(num_envs, os.cpu_count() or 1)
    self._pool = (concurrent.futures.ThreadPoolExecutor(self._threads)
                  if self._threads > 1 else None)

  def reset(self, qpos: np.ndarray):
    targets = np.concatenate([qpos[:, self._scene.arm_qpos],
                              qpos[:, self._scene.finger_qpos[:1]]], axis=1)
    for data, q, ctrl in zip(self._datas, qpos, targets):
      mujoco.mj_resetData(self._scene.model, data)
      data.qpos[:] = q
      data.ctrl[:] = ctrl
      mujoco.mj_forward(self._scene.model, data)

  def _step_one(self, index: int, targets: np.ndarray):
    model, data = self._scene.model, self._datas[index]
    start = data.ctrl.copy()
    substeps = scene_lib.SUBSTEPS // scene_lib.CONTROL_RAMP
    for fraction in scene_lib.RAMP_FRACTIONS:
      data.ctrl[:] = start + (targets - start) * fraction
      mujoco.mj_step(model, data, nstep=substeps)

  def step(self, raw_actions: np.ndarray):
    # The controller runs once, batched over all environments; then physics per environment.
    joints = np.stack([d.qpos[self._scene.arm_qpos] for d in self._datas])
    targets = robot.controller_targets(joints, raw_actions)
    if self._pool is None:
      for i, target in enumerate(targets):
        self._step_one(i, target)
    else:
      list(self._pool.map(self._step_one, range(len(self._datas)), targets))

  def qpos(self) -> np.ndarray:
    return np.stack([d.qpos.copy() for d in self._datas])

  def close(self):
    if self._pool is not None:
      self._pool.shutdown()


@functools.lru_cache(maxsize=8)
def _mjx_functions(spec: scene_lib.SceneSpec):
  """jit(vmap(reset)) and jit(vmap(step)) of a scene, cached so that every MjxPhysics of the same
  scene (and batch size) reuses one compilation."""
  import jax  # imported here so that the C back end never needs jax
  import jax.numpy as jnp
  from mujoco import mjx

  scene_model = scene_lib.load_scene(spec)
  # The JAX implementation, explicitly: the step below vmaps make_data and replaces Data fields.
  model = mjx.put_model(scene_model.model, impl="jax")
  arm_qpos = jnp.asarray(scene_model.arm_qpos)
  finger = int(scene_model.finger_qpos[0])
  substeps = scene_lib.SUBSTEPS // scene_lib.CONTROL_RAMP

  def reset_one(qpos):
    # Only qpos and ctrl are written (no forward pass: every step runs the forward dynamics
    # first anyway), which keeps this compile short. It is jitted so that its output has the
    # same placement as the step's, and the step compiles exactly once.
    ctrl = jnp.concatenate([qpos[arm_qpos], qpos[finger][None]])
    return mjx.make_data(model).replace(qpos=qpos, ctrl=ctrl)

  def step_one(data, raw_action):
    targets = robot.controller_targets(data.qpos[arm_qpos], raw_action, xp=jnp)
    start = data.ctrl

    def piece(data, fraction):
      data = data.replace(ctrl=start + (targets - start) * fraction)
      data = jax.lax.fori_loop(0, substeps, lambda _, d: mjx.step(model, d), data)
      return data, None

    data, _ = jax.lax.scan(piece, data, jnp.asarray(scene_lib.RAMP_FRACTIONS, jnp.float32))
    return data

  return jax.jit(jax.vmap(reset_one)), jax.jit(jax.vmap(step_one), donate_argnums=0)


class MjxPhysics:
  """MJX physics for N environments: one jit(vmap(control step)), compiled once per scene and
  batch size. float32, as JAX defaults to."""

  def __init__(self, scene_model: scene_lib.SceneModel, num_envs: int):
    import jax
    import jax.numpy as jnp

    self._jax, self._jnp = jax, jnp
    self._reset, self._step = _mjx_functions(scene_model.spec)
    self._data = None

  def reset(self, qpos: np.ndarray):
    self._data = self._reset(self._jnp.asarray(qpos, self._jnp.float32))

  def step(self, raw_actions: np.ndarray):
    self._data = self._step(self._data, self._jnp.asarray(raw_actions, self._jnp.float32))

  def qpos(self) -> np.ndarray:
    return np.asarray(self._jax.device_get(self._data.qpos), np.float64)

  def close(self):
    self._data = None


class VectorEnv:
  """N environments of one task setup.

  reset(initial_states) -> Observation; step(raw_actions (N, 7)) -> (Observation, rewards (N,),
  successes (N,)). Actions are raw bridge actions (delta xyz [m], delta rpy [rad], gripper 1 =
  open); the reward is 1.0 while the task is solved, else 0.0.
  """

  def __init__(self, setup: tasks_lib.TaskSetup, num_envs: int, *, backend: str = "mujoco",
               image_size: int | None = scene_lib.DEFAULT_IMAGE_SIZE,
               threads: int | None = None):
    if backend not in BACKENDS:
      raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if num_envs < 1:
      raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    self.setup = setup
    self.num_envs = num_envs
    self.backend = backend
    self.scene_model = scene_lib.load_scene(setup.scene)
    if backend == "mujoco":
      self._physics = MujocoPhysics(self.scene_model, num_envs, threads)
    else:
      self._physics = MjxPhysics(self.scene_model, num_envs)
    self._renderer = Renderer(self.scene_model, image_size) if image_size else None

  def _observe(self) -> Observation:
    qpos = self._physics.qpos()
    images = self._renderer.render(qpos) if self._renderer is not None else None
    return Observation(images, states_from_qpos(self.scene_model, qpos),
                       object_poses_from_qpos(self.scene_model, qpos))

  def reset(self, initial_states: list[tasks_lib.InitialState]) -> Observation:
    if len(initial_states) != self.num_envs:
      raise ValueError(f"need {self.num_envs} initial states, got {len(initial_states)}")
    qpos = np.stack([tasks_lib.initial_qpos(self.scene_model, s) for s in initial_states])
    self._physics.reset(qpos)
    for _ in range(SETTLE_STEPS):
      self._physics.step(np.tile(_HOLD_OPEN, (self.num_envs, 1)))
    return self._observe()

  def step(self, raw_actions: np.ndarray):
    raw_actions = np.asarray(raw_actions, np.float64)
    if raw_actions.shape != (self.num_envs, 7):
      raise ValueError(f"actions must have shape ({self.num_envs}, 7), got {raw_actions.shape}")
    if not np.all(np.isfinite(raw_actions)):
      raise ValueError("actions contain NaN or inf")
    self._physics.step(raw_actions)
    observation = self._observe()
    successes = tasks_lib.task_success(self.setup, observation.object_poses[..., :3])
    return observation, successes.astype(np.float32), successes

  def close(self):
    self._physics.close()
    if self._renderer is not None:
      self._renderer.close()

