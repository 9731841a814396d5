"""Which backend runs a workspace's hot path: chosen by argument (``backend=`` of :func:`featloc.localize`,
:meth:`featloc.model.dynamics.ModeDynamics.workspace`, ...), with ``FEATLOC_NATIVE`` as the default.

``"python"`` is the reference implementation; ``"native"`` the C++ kernels (an error when they cannot be
built or loaded); ``"auto"`` the kernels when they are available, else Python with a warning once.  Both
implement :class:`featloc.backend.base.Backend`, so the algorithms have one body each."""

from __future__ import annotations

from featloc.backend import native
from featloc.backend.base import BACKEND_NAMES, Backend
from featloc.backend.python import PYTHON

__all__ = ["backend_of", "resolve"]

_SETTINGS = {"python": "off", "native": "require", "auto": None}  # None: FEATLOC_NATIVE decides


def resolve(name: str | None, robot) -> Backend:
    """The backend called ``name`` (None: from ``FEATLOC_NATIVE``) for ``robot``."""
    if name is not None and name not in BACKEND_NAMES:
        raise ValueError(f"backend must be one of {', '.join(BACKEND_NAMES)} (or None: FEATLOC_NATIVE), got {name!r}")
    setting = _SETTINGS.get(name) if name is not None else None
    lib = native.kernels(setting)
    if lib is None:
        return PYTHON
    try:
        return native.NativeBackend(lib, robot)
    except native.NativeUnavailableError:  # e.g. a joint with nq != nv: this robot stays on Python
        if (setting or native.mode_setting()) == "require":
            raise
        return PYTHON


def backend_of(ws) -> Backend:
    """The backend of a :class:`featloc.model.dynamics.DynamicsWorkspace`, resolved once per workspace."""
    if ws.backend is None:
        ws.backend = resolve(ws.backend_name, ws.robot)
    return ws.backend
