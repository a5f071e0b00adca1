"""Simulator tests render headless: choose the GL back end before anything imports mujoco."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
