"""Chooses MuJoCo's OpenGL backend before `mujoco` is first imported: EGL when no display is present."""

from __future__ import annotations

import os
import sys


def choose_gl_backend() -> str | None:
    """Set ``MUJOCO_GL=egl`` on a Linux machine without a display, unless the user already chose a backend.

    MuJoCo reads the variable once, when ``mujoco`` is imported, so this must run first; ``collect`` calls it on import.
    Returns the backend in force (``None`` means MuJoCo's own default).
    """
    if "MUJOCO_GL" not in os.environ and sys.platform.startswith("linux"):
        if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
            os.environ["MUJOCO_GL"] = "egl"
            os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    return os.environ.get("MUJOCO_GL")
