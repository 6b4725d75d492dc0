"""Simulation of planned gaits in MuJoCo (docs/simulation.md).

MuJoCo chooses its OpenGL platform when it is first imported; offscreen rendering on a
machine without a display needs EGL, so ``MUJOCO_GL`` defaults to ``egl`` here (a value
set in the environment is kept).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
