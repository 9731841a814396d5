"""Reports: ``featloc report SCENARIO TRACE --out DIR`` = detection (unless ``--tau0``), localization, and a
directory a user can open::

    DIR/index.html        summary, table of features, the 3D view and the figures together
    DIR/result.json       the result (as ``featloc localize --json``) plus "inputs": what ``featloc view`` needs
    DIR/scene.html        self-contained Meshcat page (robot playback, tip paths, features, surfaces)
    DIR/figures/*.png     joint_fit (Fig. 10), tip_path (Fig. 11), convergence (Fig. 8), controls (Figs. 4-5)

Long work shows a progress bar on stderr (:func:`progress`, also for Monte Carlo scripts); ``quiet`` turns
bars and the printed summary off.
"""

from __future__ import annotations

import dataclasses
import html
import importlib
import inspect
import json
import sys
from pathlib import Path

import numpy as np

from featloc.estimation.problem import DEFAULT_SUBSTEPS
from featloc.io.atomic import atomic_write_text, to_json

FIGURES = {
    "joint_fit": "Measured and fitted joint angles and velocities (paper Fig. 10); dashed red: estimated impulse "
                 "times, dotted green: true ones.",
    "tip_path": "Tip path from the measured joints, the initial guess and the fitted model, with the estimated "
                "features (±1 standard error), the reconstructed surface and the truth (paper Fig. 11).",
    "controls": "Relaxed controls of detection: mode weights u and impulse controls v (paper Figs. 4-5).",
    "geometry": "Geometric stage: the measured tip path, the reconstructed surface (fitted contact lines) and its "
                "corners with their standard errors.",
    "convergence": "Convergence: log10 of the gradient norm per iteration, steepest descent then Newton "
                   "(paper Fig. 8).",
}


def progress(iterable=None, *, total=None, desc=None, quiet=False, unit="it", leave=True):
    """A tqdm progress bar on stderr (``quiet`` disables it): wrap an iterable, or use as a context manager
    and call ``.update()``.  Use it for Monte Carlo studies and batches."""
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, disable=quiet, unit=unit, leave=leave, file=sys.stderr,
                dynamic_ncols=True)


def detection_available() -> bool:
    """Whether :mod:`featloc.detection` imports here (without it a report needs ``tau0``)."""
    try:
        importlib.import_module("featloc.detection")
    except ImportError:
        return False
    return True


@dataclasses.dataclass
class Report:
    """What :func:`run_report` produced."""

    out: Path
    result: object  # LocalizationResult
    files: dict[str, Path]
    detection: object | None = None
    truth: dict | None = None

    @property
    def index(self) -> Path:
        return self.files["index"]



def run_report(scenario, trace, out, *, tau0=None, delta0=None, truth=None, substeps: int = DEFAULT_SUBSTEPS,
               smoothing_sigma: float | str | None = None, quiet: bool = False, animate: bool = True,
               detect_options: dict | None = None, topic: str | None = None, **localize_options) -> Report:
    """Detect (unless ``tau0``), localize and write the report directory ``out``.

    ``scenario``/``trace``/``truth`` are paths (recorded in result.json for ``featloc view``) or objects.
    ``topic`` is the ``JointState`` topic of a ROS bag trace (``read_trace(..., topic=)``; default: the bag's
    only one); it is recorded in result.json's ``inputs`` too.
    Detection (``featloc.detection.detect``, asked not to localize itself) gives the sequence (the
    scenario's when it has one) and tau0/delta0; if it nevertheless returns a ``.localization``, that is used.
    Without ``featloc.detection``, ``tau0`` is required.
    """
    from featloc.estimation.localization import localize
    from featloc.io.files import read_trace
    from featloc.io.scenario_toml import load_scenario
    from featloc.viz import figures as viz
    from featloc.viz import view3d

    out = Path(out)
    inputs: dict = {"substeps": int(substeps)}
    sc_path = Path(scenario).resolve() if isinstance(scenario, (str, Path)) else None
    sc = load_scenario(scenario) if sc_path is not None else scenario
    sc = sc.with_smoothing(smoothing_sigma)
    inputs["smoothing_sigma"] = sc.measurement.smoothing_sigma  # "auto" re-estimates the same on the same trace
    tr_path = Path(trace).resolve() if isinstance(trace, (str, Path)) else None
    if topic is not None and tr_path is None:
        raise ValueError(f"topic {topic!r}: a topic selects the JointState topic of a ROS bag path; the trace "
                         "given is already a Trace object")
    tr = read_trace(trace, sc.robot, topic=topic) if tr_path is not None else trace
    truth_dict, truth_path = None, None
    if isinstance(truth, (str, Path)):
        truth_path = Path(truth).resolve()
        try:
            truth_dict = json.loads(truth_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{truth}: not a JSON file: {exc}") from None
    elif truth is not None:
        truth_dict = truth if isinstance(truth, dict) else truth.to_dict()
    inputs.update(scenario=sc_path, trace=tr_path, truth=truth_path)
    if topic is not None:  # only when given, so the inputs of CSV reports stay as they were
        inputs["topic"] = topic

    steps = ["detect"] if tau0 is None else []
    steps += ["localize", "figures", "3D page", "index"]
    det = None
    with progress(total=len(steps), desc="featloc report", quiet=quiet, unit="step") as bar:
        sequence = None
        if tau0 is None:
            if not detection_available():
                raise ValueError("featloc report: feature detection (featloc.detection) is not available in this "
                                 "install: give the initial impulse times with --tau0")
            from featloc.detection import detect

            bar.set_postfix_str("detecting")
            opts = dict(detect_options or {})
            params = inspect.signature(detect).parameters
            if "localize_result" in params:  # localize here, with the report's options and progress bar
                opts.setdefault("localize_result", False)
            if "substeps" in params:
                opts.setdefault("substeps", substeps)
            det = detect(sc, tr, **opts)
            sequence = tuple(det.sequence)
            tau0, delta0 = det.tau0, (det.delta0 if delta0 is None else delta0)
            bar.update()
        res = getattr(det, "localization", None) if det is not None else None
        if res is None or not hasattr(res, "features"):
            bar.set_postfix_str("localizing")
            max_iter = int(localize_options.get("max_iter", 60))
            with progress(total=max_iter, desc="localize", quiet=quiet, leave=False) as it_bar:
                def callback(it, p, J, gn):
                    it_bar.update()
                    it_bar.set_postfix_str(f"J={J:.4g} |DJ|={gn:.2e}")

                res = localize(sc, tr, tau0, delta0, sequence=sequence, substeps=substeps, callback=callback,
                               **localize_options)
            if hasattr(det, "geometry") and hasattr(det, "friction"):  # a featloc DetectionResult: the features
                from featloc.detection import finish_localization  # as detect reports them (reconstruction, friction)

                res = finish_localization(sc, tr, det, res)
        bar.update()

        bar.set_postfix_str("figures")
        data = view3d.view_data(sc, tr, res, truth=truth_dict, substeps=substeps, initial=True)
        fig_dir = out / "figures"
        files: dict[str, Path] = {}
        truth_tau = None if truth_dict is None else truth_dict.get("tau")
        files["joint_fit"] = viz.plot_joint_fit(data.t_meas, data.q_meas, data.t_fit, data.q_fit,
                                                fig_dir / "joint_fit.png", tau=data.tau, truth_tau=truth_tau,
                                                joint_names=data.joint_names, qd_meas=data.qd_meas,
                                                qd_fit=data.qd_fit)
        init_pts = None
        if data.tau0.size:
            q0 = np.column_stack([np.interp(data.tau0, data.t_meas, data.q_meas[:, j])
                                  for j in range(data.q_meas.shape[1])])
            init_pts = sc.robot.tip_positions(q0)
        files["tip_path"] = viz.plot_tip_path(
            data.tip_meas, data.tip_fit, fig_dir / "tip_path.png", features=data.feature_positions,
            features_std=data.feature_std, tip_init=data.tip_init,
            truth_positions=None if truth_dict is None else np.asarray(truth_dict.get("positions"), float),
            surface=data.surface(), truth_surface=data.truth_surface(), initial_points=init_pts)
        if det is not None and getattr(det, "geometry", None) is not None:
            files["geometry"] = viz.plot_detection(det, fig_dir / "geometry.png")
        if det is not None and np.size(getattr(det, "u", [])) > 0:
            files["controls"] = viz.plot_relaxed_controls(det.t, det.u, det.v, fig_dir / "controls.png",
                                                          mode_names=getattr(det, "modes", None),
                                                          tau0=det.tau0)
        files["convergence"] = viz.plot_convergence(res.history, fig_dir / "convergence.png",
                                                    tol=localize_options.get("tol", 1e-5))
        bar.update()

        bar.set_postfix_str("3D page")
        files["scene"] = view3d.write_static_html(out / "scene.html", sc.robot, data, animate=animate)
        bar.update()

        bar.set_postfix_str("index")
        doc = res.to_dict()
        doc["inputs"] = inputs
        files["result"] = atomic_write_text(out / "result.json", to_json(doc))
        files["index"] = atomic_write_text(out / "index.html", index_html(sc, res, files, out, truth_dict, det))
        bar.update()
    return Report(out, res, files, det, truth_dict)


# ------------------------------------------------------------------------------------------------------------
# index.html
# ------------------------------------------------------------------------------------------------------------

_CSS = """
body { font-family: -apple-system, 'Segoe UI', Helvetica, Arial, sans-serif; margin: 0 auto; max-width: 1200px;
       padding: 1em 2em; color: #222; }
h1 { font-size: 1.5em; margin-bottom: 0.2em; } h2 { font-size: 1.15em; margin-top: 1.6em; }
.status { font-size: 0.95em; color: #555; } .ok { color: #1a7f37; font-weight: bold; }
.bad { color: #c62828; font-weight: bold; }
table { border-collapse: collapse; font-size: 0.92em; } th, td { padding: 4px 10px; text-align: right; }
th { background: #f0f2f5; border-bottom: 2px solid #ccd; } td { border-bottom: 1px solid #e4e6ea; }
td.l, th.l { text-align: left; }
iframe { width: 100%; height: 560px; border: 1px solid #ccd; border-radius: 4px; }
figure { margin: 1.2em 0; } figure img { max-width: 100%; border: 1px solid #e4e6ea; }
figcaption { font-size: 0.9em; color: #555; margin-top: 0.3em; }
.legend span { display: inline-block; margin-right: 1.2em; font-size: 0.9em; }
.sw { display: inline-block; width: 12px; height: 12px; margin-right: 4px; vertical-align: middle; }
"""


def _features_table(res, truth) -> str:
    head = ["#", "from → to", "τ [s]", "± SE [ms]", "x [mm]", "z [mm]", "± SE x, z [mm]"]
    if truth is not None:
        head += ["true τ [s]", "τ error [ms]", "position error [mm]"]
    rows = []
    tpos = None if truth is None else np.asarray(truth.get("positions"), float).reshape(-1, 2)
    for f in res.features:
        cells = [str(f.index + 1), f"{html.escape(f.from_mode)} → {html.escape(f.to_mode)}", f"{f.time:.4f}",
                 f"{f.time_std * 1e3:.3f}", f"{f.position[0] * 1e3:.3f}", f"{f.position[1] * 1e3:.3f}",
                 f"{f.position_std[0] * 1e3:.3f}, {f.position_std[1] * 1e3:.3f}"]
        if truth is not None and f.index < len(truth.get("tau", [])):
            tt = float(truth["tau"][f.index])
            err = float(np.linalg.norm(f.position - tpos[f.index])) * 1e3
            cells += [f"{tt:.4f}", f"{(f.time - tt) * 1e3:+.3f}", f"{err:.3f}"]
        elif truth is not None:
            cells += ["", "", ""]
        rows.append("<tr>" + "".join(f'<td{" class=l" if i == 1 else ""}>{c}</td>' for i, c in enumerate(cells))
                    + "</tr>")
    ths = "".join(f'<th{" class=l" if i == 1 else ""}>{h}</th>' for i, h in enumerate(head))
    return f"<table><tr>{ths}</tr>{''.join(rows)}</table>"


def index_html(scenario, res, files: dict, out: Path, truth=None, detection=None) -> str:
    """The report page: status, features table, the 3D view (iframe of scene.html) and the figures."""
    def rel(p):
        return html.escape(Path(p).relative_to(out).as_posix())

    status = ('<span class="ok">converged</span>' if res.converged else
              f'<span class="bad">NOT converged</span> ({html.escape(str(res.reason))})')
    src = "detection (relaxed hybrid optimal control)" if detection is not None else "given --tau0"
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>featloc report: {html.escape(scenario.name)}</title><style>{_CSS}</style></head><body>",
        f"<h1>featloc report: {html.escape(scenario.name)}</h1>",
        f"<p class='status'>{status} after {res.iterations} iterations ({res.elapsed_s:.1f} s); "
        f"J = {res.cost:.4g}, ‖DJ‖ = {res.grad_norm:.2g}; mode sequence "
        f"{' → '.join(html.escape(s) for s in res.sequence)}; initial impulse times "
        f"τ0 = ({', '.join(f'{t:.3f}' for t in res.tau0)}) s from {src}.</p>",
        "<h2>Features</h2>", _features_table(res, truth),
        "<p class='status'>SE: standard error from the Hessian and the residual variance; it ignores the "
        "correlation smoothing puts into the residuals and is optimistic.</p>",
        "<h2>3D view</h2>",
        "<p class='legend'><span><i class='sw' style='background:#8a8a8a'></i>measured tip path</span>"
        "<span><i class='sw' style='background:#1f5fbf'></i>fitted tip path</span>"
        "<span><i class='sw' style='background:#d62728'></i>features (ellipsoid: ±1 SE, at least 0.3 mm)</span>"
        "<span><i class='sw' style='background:#8c8c8c'></i>reconstructed surface</span>"
        + ("<span><i class='sw' style='background:#2ca02c'></i>truth</span>" if truth is not None else "")
        + f"</p><iframe src='{rel(files['scene'])}' title='3D view'></iframe>"
        f"<p class='status'>Drag to rotate, scroll to zoom; the robot plays the trace back (slowed down); "
        f"'Open Controls' shows the scene tree. <a href='{rel(files['scene'])}'>Open full page</a>.</p>",
        "<h2>Figures</h2>",
    ]
    for key, caption in FIGURES.items():
        if key in files:
            parts.append(f"<figure><img src='{rel(files[key])}' alt='{key}'><figcaption>{html.escape(caption)}"
                         "</figcaption></figure>")
    parts.append(f"<p class='status'>Files: <a href='{rel(files['result'])}'>result.json</a> "
                 f"(<code>featloc view {rel(files['result'])}</code> opens the 3D view on localhost).</p>")
    parts.append("</body></html>")
    return "\n".join(parts)
