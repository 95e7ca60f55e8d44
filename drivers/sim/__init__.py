"""The simulated two-Piper cell (MuJoCo): patchmon's embedded default and benchmark source."""

import os

# MuJoCo picks its GL backend at import time; GLFW (its default) needs a display.
os.environ.setdefault("MUJOCO_GL", "egl")
