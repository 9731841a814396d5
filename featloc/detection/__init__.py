"""Detection: the mode sequence and first guesses of the impulse times (paper Sec. II-A) and the number of
features.  ``relaxation`` solves the relaxed hybrid problem, ``hypotheses`` reads sequences and first guesses off
its controls, ``detector`` runs them (:func:`detect`), ``model_order`` chooses the number of features by BIC."""

from featloc.detection.detector import (
    Detector,
    combined_time,
    detect,
    finish_localization,
    geometry_blind,
    scale_factor,
    with_geometry,
)
from featloc.detection.hypotheses import best_start, fit_schedule, mode_segments, refine_start, start_hypotheses
from featloc.detection.model_order import select_model_order
from featloc.detection.results import Candidate, DetectionError, DetectionResult, ModelOrderResult

__all__ = ["Candidate", "Detector", "DetectionError", "DetectionResult", "ModelOrderResult", "best_start",
           "combined_time", "detect", "finish_localization", "fit_schedule", "geometry_blind", "mode_segments",
           "refine_start", "scale_factor", "select_model_order", "start_hypotheses", "with_geometry"]
