"""The LIBERO simulation client: environments, the scripted expert, demonstrations, episodes
against tail-serve, MCAP recording."""
import os

# MuJoCo and robosuite pick their GL back end when first imported, and without a display only
# EGL works: default to it before any module of this package imports them (MUJOCO_GL set by
# the user wins).
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] == "egl":
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
