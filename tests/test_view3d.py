"""3D view: scene data, the static Meshcat page (offline, server shut down), ``featloc view``, and a browser test:
headless Chromium renders the static page; the screenshot must not be blank and the page must list the scene."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest

from featloc.cli.main import main
from featloc.estimation.localization import localize
from featloc.io.atomic import to_json
from featloc.io.files import write_trace
from featloc.viz import view3d

ROOT = Path(__file__).resolve().parent.parent
LEDGE = ROOT / "examples" / "scenarios" / "ledge_finger3r.toml"


@pytest.fixture(scope="module")
def fitted(ledge, ledge_trace, tmp_path_factory):
    """A short localization near the truth (1 iteration: the view does not need a converged fit)."""
    trace, truth = ledge_trace
    res = localize(ledge, trace, truth.tau + 0.001, truth.delta, substeps=1, max_iter=1)
    d = tmp_path_factory.mktemp("view")
    write_trace(d / "trace.csv", trace)
    (d / "truth.json").write_text(to_json(truth.to_dict()))
    (d / "result.json").write_text(to_json(res.to_dict()))  # as 'featloc localize --json': no inputs recorded
    return res, truth, d


@pytest.fixture(scope="module")
def data(ledge, ledge_trace, fitted):
    res, truth, _ = fitted
    return view3d.view_data(ledge, ledge_trace[0], res, truth=truth, substeps=1, initial=False)


def test_surface_polyline_through_features_at_mode_angles():
    pos = np.array([[0.01, -0.095], [0.018, -0.089]])
    angles = {"flat": 0.0, "slope": 36.9}
    s = view3d.surface_polyline(pos, ("flat", "slope", "flat"), angles, (-0.03, 0.04))
    assert s.shape == (4, 2)
    np.testing.assert_allclose(s[1:3], pos)
    assert s[0, 1] == pytest.approx(pos[0, 1]) and s[0, 0] < -0.03  # flat, extended past the path's start
    assert s[-1, 1] == pytest.approx(pos[1, 1]) and s[-1, 0] > 0.04
    assert view3d.surface_polyline(np.empty((0, 2)), ("flat",), angles, (0, 1)).shape == (0, 2)


def test_view_data_recomputes_the_fit_from_tau_and_delta(ledge, ledge_trace, fitted, data):
    res, _, d = fitted
    sc, loaded = view3d.load_view_data(d / "result.json", scenario=LEDGE, trace=d / "trace.csv", substeps=1)
    np.testing.assert_allclose(loaded.tip_fit, data.tip_fit, atol=1e-9)
    assert loaded.tip_meas.shape == (ledge_trace[0].t.size, 3)
    assert len(loaded.features) == 2 and loaded.sequence == ("flat", "slope", "flat")
    # the fitted tip path passes through the tip at each feature
    for f in res.features:
        assert np.min(np.linalg.norm(loaded.tip_fit - f.tip, axis=1)) < 1e-3


def test_result_without_inputs_needs_scenario_and_trace(fitted):
    _, _, d = fitted
    with pytest.raises(ValueError, match="--scenario"):
        view3d.load_view_data(d / "result.json")


def test_static_html_is_self_contained_and_the_server_is_shut_down(ledge, data, monkeypatch):
    procs = []
    real = view3d.meshcat_visualizer

    def spy():
        cm = real()
        vis = cm.__enter__()
        procs.append(vis.window.server_proc)
        return _Wrap(cm, vis)

    monkeypatch.setattr(view3d, "meshcat_visualizer", spy)
    html = view3d.static_html(ledge.robot, data)
    assert procs and all(p.poll() is not None for p in procs), "meshcat server still running"
    assert "<script src" not in html and "MeshCat.Viewer" in html  # three.js and the viewer are inlined
    assert html.count("data:application/octet-binary;base64") > 20  # the scene's commands


class _Wrap:
    def __init__(self, cm, vis):
        self.cm, self.vis = cm, vis

    def __enter__(self):
        return self.vis

    def __exit__(self, *exc):
        return self.cm.__exit__(*exc)


def test_build_scene_names(ledge, data):
    with view3d.meshcat_visualizer() as vis:
        names = view3d.build_scene(vis, ledge.robot, data, animate=True)
    for n in ("measured_tip_path", "fitted_tip_path", "features/feature_1/estimate", "features/feature_2/std",
              "surface/segment_0", "truth/features/feature_1", "truth/surface/segment_2"):
        assert f"featloc/{n}" in names
    assert any(n.startswith("featloc/robot/visuals/") for n in names)


def test_view_cli_serves_on_localhost_prints_url_and_stops(fitted, capsys):
    _, _, d = fitted
    rc = main(["view", str(d / "result.json"), "--scenario", str(LEDGE), "--trace", str(d / "trace.csv"),
               "--substeps", "1", "--no-animation", "--duration", "0"])
    out = capsys.readouterr().out
    assert rc == 0
    url = next(w for w in out.split() if w.startswith("http://"))
    u = urlparse(url)
    assert u.hostname in ("127.0.0.1", "localhost")
    with socket.socket() as s:  # the server is gone once the command returns
        s.settimeout(1)
        assert s.connect_ex((u.hostname, u.port)) != 0


def test_view_cli_html_and_bad_input(fitted, tmp_path, capsys):
    _, _, d = fitted
    out = tmp_path / "v.html"
    assert main(["view", str(d / "result.json"), "--scenario", str(LEDGE), "--trace", str(d / "trace.csv"),
                 "--truth", str(d / "truth.json"), "--html", str(out), "--substeps", "1"]) == 0
    assert out.stat().st_size > 100_000
    assert main(["view", str(d / "result.json"), "--html", str(out)]) == 2
    assert "--scenario" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------------
# Browser test
# --------------------------------------------------------------------------------------------------------


def _ensure_chromium() -> str:
    exe = view3d.chromium_executable()
    if exe is None and shutil.which("apt-get") and hasattr(os, "geteuid") and os.geteuid() == 0:
        subprocess.run("apt-get update -qq && apt-get install -y -qq chromium", shell=True, check=False,
                       capture_output=True, timeout=900)
        exe = view3d.chromium_executable()
    if exe is None:
        pytest.skip("chromium not found and could not be installed (Debian: apt-get install chromium; "
                    ".ci/run installs it; or set FEATLOC_CHROMIUM)")
    return exe


@pytest.mark.slow
@pytest.mark.browser
def test_browser_renders_the_static_page(ledge, data, tmp_path):
    from PIL import Image

    _ensure_chromium()
    page = view3d.write_static_html(tmp_path / "scene.html", ledge.robot, data)
    png = view3d.chromium_screenshot(page, tmp_path / "scene.png", size=(900, 640), budget_ms=3000)
    img = np.asarray(Image.open(png).convert("RGB"), float) / 255.0
    assert img.shape[:2] == (640, 900)
    sat = img.max(axis=2) - img.min(axis=2)  # the background is a grey gradient; robot, features are colours
    assert np.mean(sat > 0.35) > 0.01, "canvas looks blank: no coloured pixels"
    assert np.std(img) > 0.03
    dom = view3d.chromium_dom(page)
    for name in ("featloc", "robot", "visuals", "measured_tip_path", "fitted_tip_path", "feature_1", "feature_2",
                 "estimate", "std", "surface", "segment_0", "truth"):
        assert f">{name}<" in dom, f"scene object {name!r} missing from the page"
    assert json.dumps("fitted_tip_path") not in page.read_text()  # names come from the rendered scene tree


def test_robot_without_visuals_gets_simple_coloured_shapes(tmp_path):
    import re

    from featloc.model.robot import load_robot

    text = (ROOT / "urdf" / "finger3r.urdf").read_text()
    bare = re.sub(r"<visual>.*?</visual>", "", text, flags=re.S)
    assert "<visual>" not in bare
    (tmp_path / "bare.urdf").write_text(bare)
    robot = load_robot(tmp_path / "bare.urdf", tip_frame="tip")
    viz = view3d._robot_visualizer(robot)
    geoms = viz.visual_model.geometryObjects
    assert len(geoms) >= robot.nv + 1  # one cylinder per link and a tip sphere
    assert all(g.meshColor[3] > 0.5 for g in geoms)
    assert any(g.name == "tip_sphere" for g in geoms)
