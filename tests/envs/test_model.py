"""The WidowX 250 model: joints and ranges as specified, MJX-friendly collisions, FK and IK."""

import mujoco
import numpy as np
import pytest

from envs import robot, scene, tasks, vector_env

SPEC = scene.SceneSpec("simkitchen1", ("red cube", "green nut"))

# wx250s numbers from the simulator issue; the fingers are scene versions 2 and 3's (9.6 cm open).
EXPECTED_RANGES = {
    "waist": (-3.1416, 3.1416), "shoulder": (-1.885, 1.990), "elbow": (-2.147, 1.606),
    "forearm_roll": (-3.1416, 3.1416), "wrist_angle": (-1.745, 2.147),
    "wrist_rotate": (-3.1416, 3.1416), "left_finger": (0.010, 0.048),
    "right_finger": (0.010, 0.048)}


@pytest.fixture(scope="module")
def scene_model():
  return scene.load_scene(SPEC)


def test_joints_and_ranges_match_the_wx250s(scene_model):
  model = scene_model.model
  for name, (low, high) in EXPECTED_RANGES.items():
    np.testing.assert_allclose(model.joint(name).range, (low, high), atol=1e-6, err_msg=name)
  assert model.joint("left_finger").type == mujoco.mjtJoint.mjJNT_SLIDE
  assert all(model.actuator(j).biastype == mujoco.mjtBias.mjBIAS_AFFINE
             for j in robot.ARM_JOINTS + ("gripper",))   # position actuators
  body_pos = lambda name: model.body(name).pos
  np.testing.assert_allclose(body_pos("shoulder_link")[2] + body_pos("upper_arm_link")[2],
                             0.1107, atol=1e-4)
  np.testing.assert_allclose(body_pos("upper_forearm_link"), (0.04975, 0, 0.25))
  np.testing.assert_allclose(body_pos("lower_forearm_link"), (0.175, 0, 0))
  np.testing.assert_allclose(body_pos("wrist_link"), (0.075, 0, 0))
  np.testing.assert_allclose(body_pos("gripper_link"), (0.065, 0, 0))
  np.testing.assert_allclose(body_pos("left_finger"), (0.066, 0, 0))


def test_collisions_are_mjx_friendly(scene_model):
  model = scene_model.model
  allowed = {int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_PLANE)}
  colliding = [(model.geom_contype[g] | model.geom_conaffinity[g]) > 0 for g in range(model.ngeom)]
  assert sum(colliding) > 10
  for g in range(model.ngeom):
    if colliding[g]:
      assert int(model.geom_type[g]) in allowed, model.geom(g).name
  assert model.nmesh == 0
  assert model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
  assert model.numeric("max_contact_points").data[0] > 0
  assert model.neq == 1 and model.eq_type[0] == mujoco.mjtEq.mjEQ_JOINT   # no weld, no connect


def test_forward_kinematics_matches_mujoco(scene_model):
  model, data = scene_model.model, mujoco.MjData(scene_model.model)
  rng = np.random.default_rng(0)
  for _ in range(5):
    joints = rng.uniform(robot.ARM_JOINT_RANGES[:, 0], robot.ARM_JOINT_RANGES[:, 1]) * 0.5
    data.qpos[scene_model.arm_qpos] = joints
    mujoco.mj_kinematics(model, data)
    _, _, pos, rot = robot.forward_kinematics(joints)
    np.testing.assert_allclose(pos, data.site_xpos[scene_model.eef_site], atol=1e-9)
    np.testing.assert_allclose(rot.ravel(), data.site_xmat[scene_model.eef_site], atol=1e-9)


def test_home_pose_points_down():
  pos, rpy = robot.eef_pose(scene.home_joints())
  np.testing.assert_allclose(pos, scene.HOME_EEF_POS, atol=1e-4)
  np.testing.assert_allclose(rpy, 0.0, atol=1e-4)


def test_ik_reaches_targets_across_the_workspace():
  rng = np.random.default_rng(1)
  joints = scene.home_joints()
  for _ in range(10):
    target = rng.uniform((0.18, -0.25, 0.02), (0.42, 0.25, 0.25))
    rpy = np.array([0.0, 0.0, rng.uniform(-1.5, 1.5)])
    solution = robot.solve_ik(joints, target, robot.euler_to_matrix(rpy),
                              robot.IKConfig(iterations=60))
    pos, reached = robot.eef_pose(solution)
    assert np.linalg.norm(pos - target) < 2e-3, (target, pos)
    assert abs(reached[2] - rpy[2]) < 1e-2
    low, high = robot.ARM_JOINT_RANGES.T
    assert np.all(solution >= low - 1e-9) and np.all(solution <= high + 1e-9)


def test_controller_tracks_delta_actions_in_physics():
  setup = tasks.TaskSetup(tasks.pick_place("red cube", "left bin"), "simkitchen1")
  env = vector_env.VectorEnv(setup, 1, image_size=None, threads=1)
  state = tasks.InitialState(np.array([[0.40, 0.12, 0.0]]), np.zeros(3))
  observation = env.reset([state])
  start = observation.states[0, :3].copy()
  action = np.array([[0.012, -0.01, -0.014, 0.0, 0.0, 0.2, 1.0]])   # 2.1 cm: within MAX_MOTION
  for _ in range(3):
    observation, _, _ = env.step(action)
  # A 5 Hz position-controlled arm trails its commanded deltas a little (< 20%).
  moved = observation.states[0, :3] - start
  np.testing.assert_allclose(moved, 3 * action[0, :3], rtol=0.2)
  assert np.all(np.abs(moved) > np.abs(2 * action[0, :3]))
  assert 0.45 < observation.states[0, 5] < 0.62
  # A command beyond the arm's speed moves it no faster: as far as one shortened to MAX_MOTION.
  reached = []
  for scale in (robot.MAX_MOTION, 0.05):
    observation = env.reset([state])
    direction = np.array([1.0, -1.0, -1.0]) / np.sqrt(3)
    observation, _, _ = env.step(np.array([[*(scale * direction), 0, 0, 0, 1.0]]))
    reached.append(observation.states[0, :3])
  np.testing.assert_allclose(reached[0], reached[1], atol=1e-4)
  assert 0.015 < np.linalg.norm(reached[0] - start) <= robot.MAX_MOTION
  env.close()


def test_command_pose_shortens_long_deltas_only():
  pos, rpy = np.array([0.3, 0.0, 0.1]), np.zeros(3)
  short = np.array([0.01, 0.0, -0.01, 0, 0, 0, 1.0])
  np.testing.assert_allclose(robot.command_pose(pos, rpy, short)[0], pos + short[:3])
  long = np.array([0.0, 0.04, -0.03, 0, 0, 0, 1.0])   # 5 cm -> MAX_MOTION, direction kept
  np.testing.assert_allclose(robot.command_pose(pos, rpy, long)[0],
                             pos + robot.MAX_MOTION * np.array([0.0, 0.8, -0.6]))


def test_the_gripper_command_is_a_switch():
  setup = tasks.TaskSetup(tasks.pick_place("red cube", "left bin"), "simkitchen1")
  env = vector_env.VectorEnv(setup, 1, image_size=None, threads=1)
  env.reset([tasks.InitialState(np.array([[0.40, 0.12, 0.0]]), np.zeros(3))])

  def opening_after(command):
    observation, _, _ = env.step(np.array([[0, 0, 0, 0, 0, 0, command]], float))
    return observation.states[0, 6]

  assert opening_after(0.6) > 0.95        # above the threshold: stays open
  assert opening_after(0.4) < 0.05        # below 0.5 (0 normalised): closes in one step
  assert opening_after(0.45) < 0.05       # still below: stays closed
  assert opening_after(0.55) > 0.95       # above: opens in one step
  env.close()
  np.testing.assert_allclose(robot.finger_target(np.array([0.0, 0.49, 0.5, 1.0])),
                             [robot.FINGER_RANGE[0]] * 2 + [robot.FINGER_RANGE[1]] * 2)


def test_render_shapes_and_domains_differ():
  frames = []
  for domain in scene.DOMAINS:
    setup = tasks.TaskSetup(tasks.pick_place("red cube", "left bin"), domain)
    env = vector_env.VectorEnv(setup, 1, image_size=32, threads=1)
    state = tasks.InitialState(np.array([[0.3, 0.0, 0.0]]), np.zeros(3))
    images = env.reset([state]).images
    env.close()
    assert images.shape == (1, 32, 32, 3) and images.dtype == np.uint8
    assert images.std() > 10
    frames.append(images[0].astype(float))
  assert len(scene.DOMAINS) >= 6 and len(scene.HELD_OUT_DOMAINS) >= 1
  assert set(scene.HELD_OUT_DOMAINS).isdisjoint(scene.TRAIN_DOMAINS)
  for i in range(len(frames)):
    for j in range(i):
      assert np.abs(frames[i] - frames[j]).mean() > 5, (i, j)


def test_bad_inputs_raise():
  with pytest.raises(ValueError, match=r"unknown domain 'nowhere'; allowed: \['simkitchen1'"):
    scene.SceneSpec("nowhere", ("red cube",))
  with pytest.raises(ValueError, match=r"unknown object 'red mug'; allowed: \['blue cylinder'"):
    scene.SceneSpec("simkitchen1", ("red mug",))
  with pytest.raises(ValueError, match=r"unknown container 'pot'; allowed: \['left bin', 'right"):
    tasks.pick_place("red cube", "pot")
  setup = tasks.TaskSetup(tasks.pick_place("red cube", "left bin"), "simkitchen1")
  with pytest.raises(ValueError, match=r"image size 100 is not served .* allowed: \[16, 32, 64"):
    vector_env.VectorEnv(setup, 1, image_size=100)
  with pytest.raises(ValueError, match="backend"):
    vector_env.VectorEnv(setup, 1, backend="bullet")
  env = vector_env.VectorEnv(setup, 1, image_size=None, threads=1)
  with pytest.raises(ValueError, match="shape"):
    env.step(np.zeros((2, 7)))
  env.close()
