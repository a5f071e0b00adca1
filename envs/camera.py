"""How large the task objects appear in the policy's image: the measure the default image size
and the camera framing were chosen by.

An object's pixel size is the side of a square with as many pixels as the object covers in the
rendered frame (segmentation rendering, so occlusion by the arm or the other object counts):
sqrt(area). It is conservative: a disc of diameter d pixels has a pixel size of 0.89 d.
"""

from __future__ import annotations

import mujoco
import numpy as np

from envs import scene as scene_lib
from envs import tasks as tasks_lib

MIN_PIXEL_SIZE = 6.0   # every task object must span at least this many pixels (issue 45)


class ObjectMaskRenderer:
  """Renders which pixels of the fixed camera each scene object covers, for any qpos.

  An object's pixels are those that change when it is moved out of sight (below the table top):
  occlusion by the arm or the other objects counts, and it needs nothing but the RGB renderer
  the environments use.
  """

  HIDDEN_Z = -0.5   # [m] under the table top, inside its opaque body

  def __init__(self, scene_model: scene_lib.SceneModel, image_size: int):
    scene_lib.check_image_size(image_size)
    self._scene = scene_model
    self._data = mujoco.MjData(scene_model.model)
    self._renderer = mujoco.Renderer(scene_model.model, image_size, image_size)

  def _render(self, qpos):
    self._data.qpos[:] = qpos
    mujoco.mj_kinematics(self._scene.model, self._data)
    mujoco.mj_camlight(self._scene.model, self._data)
    self._renderer.update_scene(self._data, scene_lib.CAMERA_NAME)
    return self._renderer.render().astype(np.int16)

  def object_masks(self, qpos: np.ndarray) -> np.ndarray:
    """(nq,) -> (K, H, W) bool, the pixels each scene object covers."""
    frame = self._render(qpos)
    masks = []
    for address in self._scene.object_qpos:
      hidden = np.array(qpos, float)
      hidden[address + 2] = self.HIDDEN_Z
      masks.append(np.abs(self._render(hidden) - frame).max(axis=-1) > 0)
    return np.stack(masks)

  def close(self):
    self._renderer.close()


def pixel_sizes(setup: tasks_lib.TaskSetup, state: tasks_lib.InitialState,
                image_size: int = scene_lib.DEFAULT_IMAGE_SIZE) -> dict[str, float]:
  """{object name: pixel size} of every scene object of `setup` at `state` (arm at its start),
  in the camera at `image_size` x `image_size`."""
  scene_model = scene_lib.load_scene(setup.scene)
  renderer = ObjectMaskRenderer(scene_model, image_size)
  try:
    masks = renderer.object_masks(tasks_lib.initial_qpos(scene_model, state))
  finally:
    renderer.close()
  return {name: float(np.sqrt(mask.sum())) for name, mask in zip(setup.scene.objects, masks)}


def object_pixel_size(obj: str, domain: str, xy_yaw=(0.36, 0.0, 0.0),
                      image_size: int = scene_lib.DEFAULT_IMAGE_SIZE) -> float:
  """The pixel size of one object alone on the table of `domain` at (x [m], y [m], yaw [rad])."""
  setup = tasks_lib.TaskSetup(tasks_lib.pick_place(obj, scene_lib.BINS[0]), domain)
  state = tasks_lib.InitialState(np.array([xy_yaw], float), np.zeros(3))
  return pixel_sizes(setup, state, image_size)[obj]


def spawn_corners(obj: str) -> list[tuple[float, float]]:
  """The (x, y) [m] corners of the patch where `obj`'s centre can start: the farthest from the
  camera are where it looks smallest."""
  radius = scene_lib.OBJECTS[obj].radius
  xs = (tasks_lib.SPAWN_X[0] + radius, tasks_lib.SPAWN_X[1] - radius)
  ys = (tasks_lib.SPAWN_Y[0] + radius, tasks_lib.SPAWN_Y[1] - radius)
  return [(x, y) for x in xs for y in ys]


def pixel_size_survey(image_size: int = scene_lib.DEFAULT_IMAGE_SIZE,
                      yaws: int = 4) -> dict[str, dict[str, float]]:
  """{object: {domain: the smallest pixel size over the spawn patch's corners and `yaws` evenly
  spaced yaws}}, each object alone on the table with the arm at home (so that nothing but the
  pose and the camera decide)."""
  survey = {}
  for obj in scene_lib.OBJECTS:
    survey[obj] = {}
    for domain in scene_lib.DOMAINS:
      setup = tasks_lib.TaskSetup(tasks_lib.pick_place(obj, scene_lib.BINS[0]), domain)
      scene_model = scene_lib.load_scene(setup.scene)
      renderer = ObjectMaskRenderer(scene_model, image_size)
      try:
        sizes = []
        for x, y in spawn_corners(obj):
          for yaw in np.linspace(0, np.pi / 2, yaws, endpoint=False):
            state = tasks_lib.InitialState(np.array([[x, y, yaw]]), np.zeros(3))
            mask = renderer.object_masks(tasks_lib.initial_qpos(scene_model, state))[0]
            sizes.append(float(np.sqrt(mask.sum())))
      finally:
        renderer.close()
      survey[obj][domain] = min(sizes)
  return survey
