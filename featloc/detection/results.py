"""Results of detection: plain dataclasses (the relaxed controls, the hypothesis, the model-order table).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from featloc.detection.relaxation import RelaxationResult
from featloc.estimation.results import LocalizationResult


class DetectionError(ValueError):
    """Bad detection input."""


@dataclass
class DetectionResult:
    """Outcome of :func:`detect`: the hypothesis (from the geometric stage or the relaxation), the relaxed
    signals when the relaxation ran, and the final localization."""

    sequence: tuple[str, ...]
    tau0: np.ndarray
    delta0: np.ndarray  # (K, n)
    t: np.ndarray  # (K_grid,) start of each control interval (empty without a relaxation)
    u: np.ndarray  # (K_grid, N) mode weights, columns in the order of ``modes``
    v: np.ndarray  # (K_grid, n) velocity inputs
    modes: tuple[str, ...]
    switch_times: np.ndarray
    spikes: np.ndarray  # times of the spikes of |v| above the threshold
    relaxation: RelaxationResult | None = field(repr=False)
    localization: LocalizationResult | None = field(repr=False, default=None)
    sequence_given: bool = False
    elapsed_s: float = 0.0
    start: str = "relaxation"  # which hypothesis localization starts from (see start_hypotheses)
    start_tau0: np.ndarray | None = None
    start_delta0: np.ndarray | None = None
    schedule_times: np.ndarray | None = None  # switch times of the given sequence's nearest schedule (fit_schedule)
    # what proposed the sequence and tau0: "geometric", "relaxation", "friction" (the geometric segments' friction
    # chosen by model fits, featloc.detection.friction), or "starts" (a given sequence whose relaxation failed: the
    # cost-scored first guesses that need none)
    method: str = "relaxation"
    geometry: object | None = field(repr=False, default=None)  # the featloc.detection.geometric.GeometricResult
    choice: str = ""  # how the final features were chosen from the geometry and the localization
    friction: object | None = field(repr=False, default=None)  # featloc.detection.friction.FrictionSelection

    @property
    def converged(self) -> bool:
        return self.localization is not None and self.localization.converged

    def to_dict(self) -> dict:
        out = {"sequence": list(self.sequence), "tau0": self.tau0.tolist(), "delta0": self.delta0.tolist(),
               "sequence_given": self.sequence_given, "switch_times": self.switch_times.tolist(),
               "spikes": self.spikes.tolist(), "detection_elapsed_s": self.elapsed_s, "start": self.start,
               "start_tau0": None if self.start_tau0 is None else self.start_tau0.tolist(),
               "schedule_times": None if self.schedule_times is None else self.schedule_times.tolist(),
               "method": self.method, "choice": self.choice,
               "relaxation": None if self.relaxation is None else
               {k: v for k, v in self.relaxation.to_dict().items() if k not in ("t", "weights", "v")},
               "geometry": None if self.geometry is None else self.geometry.to_dict(),
               "friction": None if self.friction is None else self.friction.to_dict()}
        if self.localization is not None:
            loc = self.localization.to_dict()
            loc.pop("sequence")
            loc.pop("tau0")
            loc.pop("delta0")
            out.update(loc)
        return out


@dataclass(frozen=True)
class Candidate:
    """One fitted hypothesis of :func:`select_model_order`."""

    sequence: tuple[str, ...]
    K: int
    cost: float
    rss: float
    n_params: int
    bic: float
    converged: bool
    tau: np.ndarray

    def to_dict(self) -> dict:
        return {"sequence": list(self.sequence), "K": self.K, "cost": self.cost, "rss": self.rss,
                "n_params": self.n_params, "bic": self.bic, "converged": self.converged, "tau": self.tau.tolist()}


@dataclass
class ModelOrderResult:
    table: list[Candidate]
    choice: Candidate
    n_eff: float

    def to_dict(self) -> dict:
        return {"table": [c.to_dict() for c in self.table], "choice": self.choice.to_dict(), "n_eff": self.n_eff}
