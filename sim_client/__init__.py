"""The LIBERO simulation client: environments, the scripted expert, demonstrations, episodes
against tail-serve, MCAP recording."""
import logging
import os

# MuJoCo and robosuite pick their GL back end when first imported, and without a display only
# EGL works: default to it before any module of this package imports them (MUJOCO_GL set by
# the user wins).
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] == "egl":
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


class _NoMacroFileNotice(logging.Filter):
    """robosuite says in 3 warning lines at every import that it has no private macro file (a
    per-checkout developer settings file TAIL does not use). Dropped here, before any module of
    this package imports robosuite; every other robosuite message still comes through."""

    NOTICE = ("No private macro file found", "It is recommended to use a private macro file", "To setup, run: python")

    def filter(self, record: logging.LogRecord) -> bool:
        msg = str(record.msg)
        return not (msg.startswith(self.NOTICE[:2]) or (msg.startswith(self.NOTICE[2]) and "setup_macros.py" in msg))


logging.getLogger("robosuite_logs").addFilter(_NoMacroFileNotice())  # robosuite's ROBOSUITE_DEFAULT_LOGGER
