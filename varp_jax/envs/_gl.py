"""Pick a working headless OpenGL backend for MuJoCo before anything renders.

If ``MUJOCO_GL`` is set it is respected. Otherwise EGL, then OSMesa, are tried in a child
process (a failed GL init can abort a process) and the first that creates a context is set in
``os.environ`` so that worker processes inherit it. If none works, the error names the Debian
packages to install.
"""

from __future__ import annotations

import os
import subprocess
import sys

_PROBE = (
    "import os, mujoco\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\".1\"/></worldbody></mujoco>')\n"
    "r = mujoco.Renderer(m, 8, 8); d = mujoco.MjData(m); r.update_scene(d); r.render(); r.close()\n"
)
_INSTALL_HINT = (
    "No headless OpenGL backend works for MuJoCo. On Debian/Ubuntu install the EGL (or OSMesa) "
    "libraries: `apt-get install -y libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6` "
    "(scripts/setup.sh does this), or set MUJOCO_GL yourself."
)
_checked: str | None = None


def ensure_gl() -> str:
    """Return the MuJoCo GL backend in use, choosing and exporting one if ``MUJOCO_GL`` is unset."""
    global _checked
    if _checked is not None:
        return _checked
    if os.environ.get("MUJOCO_GL"):
        _checked = os.environ["MUJOCO_GL"]
        return _checked
    for backend in ("egl", "osmesa"):
        env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
        try:
            ok = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                                timeout=60).returncode == 0
        except (OSError, subprocess.TimeoutExpired):
            ok = False
        if ok:
            os.environ["MUJOCO_GL"] = backend
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            _checked = backend
            return backend
    raise RuntimeError(_INSTALL_HINT)
