"""Figures (headless matplotlib) and ``featloc report``: the directory it writes, detection or --tau0."""

from __future__ import annotations

import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from featloc.cli.main import main
from featloc.io.atomic import to_json
from featloc.io.files import write_trace
from featloc.viz import figures as visualization
from featloc.viz import report

ROOT = Path(__file__).resolve().parent.parent
LEDGE = ROOT / "examples" / "scenarios" / "ledge_finger3r.toml"
PNG = b"\x89PNG"


def _is_png(p) -> bool:
    p = Path(p)
    return p.is_file() and p.read_bytes()[:4] == PNG and p.stat().st_size > 5000


@pytest.fixture(scope="module")
def files(ledge_trace, tmp_path_factory):
    trace, truth = ledge_trace
    d = tmp_path_factory.mktemp("report-in")
    write_trace(d / "trace.csv", trace)
    (d / "truth.json").write_text(to_json(truth.to_dict()))
    return d, truth


@pytest.mark.slow
def test_monte_carlo_and_control_figures(tmp_path):
    sig = np.array([0.0, 0.005, 0.01, 0.02])
    sd = np.column_stack((0.08 * sig, 0.12 * sig)) + 1e-5
    assert _is_png(visualization.plot_noise_study(sig, sd, tau_se_hessian=sd / 5, path=tmp_path / "f9.png"))
    assert _is_png(visualization.plot_noise_study(sig, sd[:, :1], path=tmp_path / "f9b.png"))
    ang = np.array([11.5, 20, 36.9, 53.1])
    assert _is_png(visualization.plot_angle_study(ang, np.column_stack((1 / ang**2, 2 / ang**2)),
                                                  path=tmp_path / "f12.png"))
    t = np.linspace(0, 0.38, 381)
    u = np.column_stack((t < 0.25, t >= 0.25)).astype(float)
    v = np.column_stack((np.exp(-((t - 0.25) / 0.004) ** 2), -np.exp(-((t - 0.33) / 0.004) ** 2)))
    assert _is_png(visualization.plot_relaxed_controls(t, u, v, tmp_path / "f45.png", threshold=0.5,
                                                       tau0=[0.25, 0.33], mode_names=["flat", "slope"]))
    hist = {"grad_norm": [10, 1, 0.1, 1e-4, 1e-9], "method": ["steepest", "steepest", "newton", "newton", "stop"]}
    assert _is_png(visualization.plot_convergence(hist, tmp_path / "f8.png", tol=1e-5))
    assert _is_png(visualization.plot_convergence({"σ = 0": hist, "σ = 0.1": hist}, tmp_path / "f8b.png"))
    fig = visualization.plot_angle_study(ang, np.ones((4, 2)))  # no path: the Figure
    assert fig.axes[0].get_xlabel() == "slope angle [deg]"


def test_progress_quiet():
    assert list(report.progress(range(3), quiet=True, desc="x")) == [0, 1, 2]


@pytest.mark.slow
def test_report_with_tau0(files, tmp_path, capsys):
    d, truth = files
    out = tmp_path / "rep"
    rc = main(["report", str(LEDGE), str(d / "trace.csv"), "--out", str(out), "--tau0",
               ",".join(str(t + 0.001) for t in truth.tau), "--truth", str(d / "truth.json"), "--substeps", "1",
               "--max-iter", "2", "--quiet"])
    cap = capsys.readouterr()
    assert rc in (0, 1)
    assert cap.out == "" and "featloc report:   " not in cap.err  # --quiet: no bars, no table
    for name in ("index.html", "result.json", "scene.html"):
        assert (out / name).is_file()
    for fig in ("joint_fit", "tip_path", "convergence"):
        assert _is_png(out / "figures" / f"{fig}.png")
    assert not (out / "figures" / "controls.png").exists()  # no detection ran
    doc = json.loads((out / "result.json").read_text())
    assert Path(doc["inputs"]["scenario"]) == LEDGE.resolve() and doc["inputs"]["substeps"] == 1
    index = (out / "index.html").read_text()
    assert "flat → slope" in index and "slope → flat" in index and "true τ [s]" in index
    assert "src='scene.html'" in index and "src='figures/tip_path.png'" in index
    # the JSON records its inputs: view needs no --scenario/--trace
    assert main(["view", str(out / "result.json"), "--html", str(tmp_path / "v.html")]) == 0
    assert (tmp_path / "v.html").stat().st_size > 100_000


def test_report_without_detection_requires_tau0(files, tmp_path, monkeypatch, capsys):
    d, _ = files
    monkeypatch.setitem(sys.modules, "featloc.detection", None)  # import featloc.detection -> ImportError
    assert not report.detection_available()
    rc = main(["report", str(LEDGE), str(d / "trace.csv"), "--out", str(tmp_path / "r"), "--quiet"])
    assert rc == 2
    assert "--tau0" in capsys.readouterr().err
    assert not (tmp_path / "r" / "index.html").exists()


@pytest.mark.slow
def test_report_uses_detection_when_available(files, tmp_path, monkeypatch, capsys):
    d, truth = files
    calls = []

    def detect(scenario, trace, **options):
        calls.append(scenario.sequence)
        t = np.asarray(trace.t)
        u = np.column_stack(((t < 0.25) | (t > 0.33), (t >= 0.25) & (t <= 0.33))).astype(float)
        v = np.zeros((t.size, 2))
        return types.SimpleNamespace(sequence=scenario.sequence, tau0=truth.tau + 0.001, delta0=truth.delta,
                                     t=t, u=u, v=v, localization=None)

    fake = types.ModuleType("featloc.detection")
    fake.detect = detect
    fake.register_cli = lambda subparsers: None
    monkeypatch.setitem(sys.modules, "featloc.detection", fake)
    out = tmp_path / "rep"
    rc = main(["report", str(LEDGE), str(d / "trace.csv"), "--out", str(out), "--substeps", "1",
               "--max-iter", "1", "--no-animation"])
    assert rc in (0, 1) and calls == [("flat", "slope", "flat")]
    assert _is_png(out / "figures" / "controls.png")
    index = (out / "index.html").read_text()
    assert "from detection" in index and "figures/controls.png" in index
    assert "wrote" in capsys.readouterr().out
