"""The MuJoCo/MJX WidowX 250 simulator of ptr-jax (scene version 4): scene, controller, tasks,
scripted demonstrators, the PTR suites, dataset generation, batched evaluation and the camera's
pixel sizes of the objects (docs/simulator.md).

Typical use:
  suite = envs.suites.get_suite("bin_sort")
  result = envs.evaluate(policy_fn, suite="bin_sort", task=suite.target_tasks[0],
                         num_episodes=100, seed=0, backend="mujoco")
  print(result.success_rate, result.interval)

Rendering uses `mujoco.Renderer` through EGL by default (NVIDIA's on GPU machines, Mesa's llvmpipe
on CPU: Debian packages libegl1 libopengl0 libegl-mesa0 libgl1-mesa-dri). Where EGL is missing, set
MUJOCO_GL=osmesa (libosmesa6) before the first import of mujoco.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from envs import suites  # noqa: E402
from envs.evaluation import (EvalResult, domain_contact_sheet, evaluate,  # noqa: E402
                             evaluate_demonstrator, wilson_interval)
from envs.generation import load_episodes, save_episodes  # noqa: E402
from envs.vector_env import VectorEnv  # noqa: E402

__all__ = ["EvalResult", "VectorEnv", "domain_contact_sheet", "evaluate", "evaluate_demonstrator",
           "load_episodes", "save_episodes", "suites", "wilson_interval"]
