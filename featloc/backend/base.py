"""The one interface of the hot path.  The algorithms (:func:`featloc.model.hybrid.simulate`,
:func:`featloc.estimation.adjoints.sensitivities`) are written once against it; :mod:`featloc.backend.python`
(the reference) and :mod:`featloc.backend.native` (the C++ kernels) implement it."""

from __future__ import annotations

from typing import Protocol

import numpy as np

__all__ = ["BACKEND_NAMES", "Backend"]

BACKEND_NAMES = ("auto", "native", "python")


class Backend(Protocol):
    """Vector fields at single states, RK4 segments with the cost's quadrature, linearizations along a
    trajectory, the backward psi/Omega sweep and state transitions (paper Sec. II-B and II-C)."""

    name: str

    def concurrency(self) -> int:
        """How many independent simulations are worth running at once, each on a thread and workspace of its own
        (:func:`featloc.model.hybrid.simulate_many`): the kernels release the GIL, the Python path holds it."""
        ...

    def point(self, mode, x: np.ndarray, t: float, ws, derivatives: bool = True
              ) -> tuple[np.ndarray, np.ndarray | None]:
        """The vector field f and (when ``derivatives``) D1f at one state (the relaxation's Heun steps)."""
        ...

    def segment(self, mode, i: int, nodes: np.ndarray, x: np.ndarray, ws, xr_nodes=None, xr_mid=None, loss=None,
                step_costs: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
        """RK4 through segment ``i`` on ``nodes`` from ``x``: states X, vector field F at the nodes, and the
        cost J of eq. (4) when a reference is given."""
        ...

    def linearize(self, mode, X: np.ndarray, t: np.ndarray, ws, *, second: bool = False, central: bool = False,
                  want_ft: bool = True) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """D1f, D2f and D1^2 f at every row of ``X``."""
        ...

    def backward(self, psi: np.ndarray, Om: np.ndarray | None, h, A_nodes, A_mid, T_nodes, T_mid, e_nodes, e_mid,
                 loss) -> tuple[np.ndarray, np.ndarray | None]:
        """psi (eq. 6) and Omega (eq. 16) swept back over one segment; ``T_nodes``/``T_mid`` None with ``Om``
        given: the Gauss-Newton Omega, without the ``psi . D1^2 f`` term."""
        ...

    def transition(self, h, A_nodes, A_mid) -> np.ndarray:
        """Phi over one segment."""
        ...
