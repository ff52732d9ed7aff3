"""All OpenGL context creation in one place: a headless EGL context through moderngl.

``moderngl.create_standalone_context()`` with no backend tries X11 and fails on a headless machine,
so facerig always asks for ``backend="egl"``.  When EGL or Mesa is missing the user gets one line that
says what to install.
"""

from __future__ import annotations

import os

from facerig.errors import GLUnavailableError

MESA_PACKAGES = "libegl1 libgl1-mesa-dri libegl-mesa0 libgles2 libgbm1"
INSTALL_HINT = f"install Debian's Mesa EGL packages: apt-get install -y {MESA_PACKAGES}"


def create_context(require: int = 330):
    """A standalone headless moderngl context (EGL); :class:`GLUnavailableError` if there is none."""
    try:
        import moderngl
    except ImportError as exc:
        raise GLUnavailableError(f"moderngl is not installed ({exc}); pip install moderngl") from None
    # llvmpipe shares the cores with torch and numpy; the runtime may cap it on purpose.
    os.environ.setdefault("LP_NUM_THREADS", str(os.cpu_count() or 2))
    try:
        ctx = moderngl.create_standalone_context(require=require, backend="egl")
    except Exception as exc:  # noqa: BLE001 - glcontext raises bare Exceptions for a missing libEGL
        raise GLUnavailableError(f"no headless OpenGL via EGL ({exc}); {INSTALL_HINT}") from None
    return ctx


def renderer_name(ctx) -> str:
    return f"{ctx.info.get('GL_RENDERER', '?')} (GL {ctx.version_code})"
