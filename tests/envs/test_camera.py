"""The camera's pixel size of an object, by which the image sizes were checked."""

import numpy as np
import pytest

from envs import camera, scene, tasks


def test_pixel_size_scales_with_the_image_and_the_distance():
  near = (tasks.SPAWN_X[1] - 0.04, 0.0, 0.0)   # the camera stands beyond the objects (+x)
  far = (tasks.SPAWN_X[0] + 0.04, 0.0, 0.0)
  at_64 = camera.object_pixel_size("red cube", "simkitchen1", near, 64)
  at_128 = camera.object_pixel_size("red cube", "simkitchen1", near, 128)
  # Twice the resolution, twice the side (within the rasterisation of a ~10-pixel square).
  assert at_128 == pytest.approx(2 * at_64, rel=0.15)
  assert camera.object_pixel_size("red cube", "simkitchen1", far, 64) < at_64
  # A 4.4 cm cube about 0.4 m from a camera of 42 degrees: 4.4 / (2 * 0.4 * tan 21) * 64 = 9.2.
  assert 7.5 < at_64 < 11.5


def test_pixel_sizes_count_only_what_the_camera_sees():
  setup = tasks.TaskSetup(tasks.pick_place("red cube", "left bin"), "simkitchen1",
                          ("white brick",))
  apart = tasks.InitialState(np.array([[0.40, -0.08, 0.0], [0.40, 0.08, 0.0]]), np.zeros(3))
  sizes = camera.pixel_sizes(setup, apart, 64)
  assert set(sizes) == {"red cube", "white brick"}
  assert sizes["white brick"] > sizes["red cube"] > 0    # the brick is the larger one
  # The brick straight behind the cube, seen from the camera, is partly hidden by it.
  hidden = tasks.InitialState(np.array([[0.42, 0.0, 0.0], [0.33, 0.0, 0.0]]), np.zeros(3))
  assert camera.pixel_sizes(setup, hidden, 64)["white brick"] < sizes["white brick"]


def test_every_task_object_spans_six_pixels_at_the_default_size_in_one_domain():
  # The full survey over every domain is `python -m benchmarks.sim --pixel_sizes`.
  from experiments.configs import ptr_sim
  # The table trains on the scene's default frames, and its CPU scales on 64 x 64 ones: every
  # task object must span the minimum at the smaller of the two.
  assert ptr_sim.IMAGE_SIZE == scene.DEFAULT_IMAGE_SIZE == 128 and ptr_sim.SMOKE_IMAGE_SIZE == 64
  for obj in scene.OBJECTS:
    smallest = min(camera.object_pixel_size(obj, "simkitchen7", (x, y, 0.0), 64)
                   for x, y in camera.spawn_corners(obj)[:1])   # a corner farthest away
    assert smallest >= camera.MIN_PIXEL_SIZE, (obj, smallest)


def test_bad_image_sizes_are_refused():
  with pytest.raises(ValueError, match=r"image size 50 is not served .* allowed: \[16, 32"):
    camera.object_pixel_size("red cube", "simkitchen1", image_size=50)
  with pytest.raises(ValueError, match="unknown domain 'simkitchen9'"):
    camera.object_pixel_size("red cube", "simkitchen9")
