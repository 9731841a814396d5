"""3D view (Meshcat): the robot tracing the surface, the measured and fitted tip paths, the features.

The scene (all under ``/meshcat/featloc``):

=====================================  =======================================================================
``robot/visuals/<geometry>``           the robot from its URDF (Pinocchio ``MeshcatVisualizer``); simple shapes
                                       where the URDF has no visuals, a colour where it has none
``measured_tip_path``                  tip positions by forward kinematics of the measured joint angles (grey)
``fitted_tip_path``                    tip path of the fitted hybrid trajectory (blue)
``features/feature_<k>/estimate``      estimated surface point of feature k (solid sphere)
``features/feature_<k>/std``           its standard-error extent (translucent ellipsoid, 1 sigma in x and z)
``surface/segment_<i>``                the reconstructed surface: strips through the features at the modes' angles
``truth/features/feature_<k>``         true corners when the truth is known (green)
``truth/surface/segment_<i>``          the true surface (green, translucent)
=====================================  =======================================================================

The ``featloc`` root is translated by minus the centre of the traced region, so that the viewer orbits
about it.  The trace is played back as a Meshcat animation , slowed down so that it lasts about
:data:`PLAYBACK_SECONDS`.  :class:`ViewData` holds everything the scene needs as plain arrays; build it with
:func:`view_data` (from a scenario, a trace and a result) or :func:`load_view_data` (from a result JSON).
"""

from __future__ import annotations

import contextlib
import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from featloc.estimation.problem import DEFAULT_SUBSTEPS

ROOT = "featloc"
PLAYBACK_SECONDS = 8.0
ANIMATION_FRAMES = 120

# Colours (0xRRGGBB)
C_MEASURED = 0x8A8A8A
C_FITTED = 0x1F5FBF
C_FEATURE = 0xD62728
C_SURFACE = 0x8C8C8C
C_TRUTH = 0x2CA02C
_PALETTE = [(0.20, 0.45, 0.80, 1.0), (0.90, 0.55, 0.15, 1.0), (0.35, 0.65, 0.35, 1.0), (0.60, 0.40, 0.70, 1.0)]


# ------------------------------------------------------------------------------------------------------------
# Data
# ------------------------------------------------------------------------------------------------------------


@dataclass
class ViewData:
    """What the 3D view and the figures show, as plain arrays (SI units; positions in the world frame)."""

    t_meas: np.ndarray  # (N,)
    q_meas: np.ndarray  # (N, nv) model coordinates
    tip_meas: np.ndarray  # (N, 3)
    t_fit: np.ndarray  # (M,)
    q_fit: np.ndarray  # (M, nv)
    qd_fit: np.ndarray  # (M, nv)
    tip_fit: np.ndarray  # (M, 3)
    features: list[dict]  # Feature.to_dict() entries
    sequence: tuple[str, ...]
    angles_deg: dict[str, float]
    tau: np.ndarray
    tau0: np.ndarray
    tau_std: np.ndarray
    truth: dict | None = None  # {"tau": (K,), "positions": (K, 2), ...}
    tip_init: np.ndarray | None = None  # (M, 3) tip path of the initial guess (tau0, delta0)
    t_init: np.ndarray | None = None
    q_init: np.ndarray | None = None
    joint_names: tuple[str, ...] = ()
    qd_meas: np.ndarray | None = None  # (N, nv) velocities of the reference (smoothed, differentiated)
    meta: dict = field(default_factory=dict)

    @property
    def feature_positions(self) -> np.ndarray:
        return np.array([f["position"] for f in self.features], float).reshape(-1, 2)

    @property
    def feature_std(self) -> np.ndarray:
        return np.array([f["position_std"] for f in self.features], float).reshape(-1, 2)

    def surface(self) -> np.ndarray:
        """Vertices (P, 2) [x, z] of the reconstructed surface (see :func:`surface_polyline`)."""
        return surface_polyline(self.feature_positions, self.sequence, self.angles_deg, self._x_range())

    def truth_surface(self) -> np.ndarray | None:
        if self.truth is None or not len(self.truth.get("positions", [])):
            return None
        seq = tuple(self.truth.get("sequence") or self.sequence)
        return surface_polyline(np.asarray(self.truth["positions"], float), seq, self.angles_deg, self._x_range())

    def _x_range(self) -> tuple[float, float]:
        x = np.concatenate((self.tip_meas[:, 0], self.tip_fit[:, 0]))
        return float(np.min(x)), float(np.max(x))


def surface_polyline(positions, sequence, angles_deg, x_range) -> np.ndarray:
    """Reconstructed surface: the features joined in order, extended before the first and after the last
    along the first and last mode's angle to cover ``x_range`` (x_min, x_max).  Returns (P, 2) [x, z]."""
    pos = np.asarray(positions, float).reshape(-1, 2)
    if pos.shape[0] == 0 or not sequence:
        return np.empty((0, 2))

    def direction(name):
        a = math.radians(angles_deg[name])
        return np.array([math.cos(a), math.sin(a)])

    d0, d1 = direction(sequence[0]), direction(sequence[-1])
    x0, x1 = x_range
    l0 = max(pos[0, 0] - x0, 0.0) / max(abs(d0[0]), 0.2) + 0.005
    l1 = max(x1 - pos[-1, 0], 0.0) / max(abs(d1[0]), 0.2) + 0.005
    return np.vstack((pos[0] - l0 * d0, pos, pos[-1] + l1 * d1))


def _as_features(result) -> list[dict]:
    if isinstance(result, dict):
        return [dict(f) for f in result.get("features", [])]
    return [f.to_dict() for f in result.features]


def _get(result, key):
    return result[key] if isinstance(result, dict) else getattr(result, key)


def fitted_trajectory(scenario, trace, tau, delta, *, sequence=None, substeps: int = DEFAULT_SUBSTEPS,
                      smoothing_sigma=None, reference=None):
    """The hybrid trajectory for impulse times ``tau`` and impulses ``delta`` (the fit the optimizer made)."""
    from featloc.estimation.problem import build_problem
    from featloc.estimation.reference import make_reference

    if reference is None:
        sigma = scenario.measurement.smoothing_sigma if smoothing_sigma is None else smoothing_sigma
        reference = make_reference(trace, scenario.robot, smoothing_sigma=sigma,
                                   measured_joints=scenario.measurement.measured_joints)
    problem = build_problem(scenario, reference, sequence, substeps=substeps)
    tau = np.asarray(tau, float).ravel()
    delta = np.asarray(delta, float).reshape(tau.size, problem.m)
    return problem.trajectory(np.concatenate((tau, delta.ravel()))), reference


def view_data(scenario, trace, result, *, truth=None, trajectory=None, substeps: int = DEFAULT_SUBSTEPS,
              smoothing_sigma=None, initial: bool = True, meta: dict | None = None) -> ViewData:
    """Assemble :class:`ViewData` from a scenario, the trace and a result (``LocalizationResult`` or its JSON
    dict).  The fitted trajectory is ``result.trajectory`` when present, else recomputed from tau and delta
    (one forward simulation); with ``initial`` the initial guess (tau0, delta0) is simulated too (Fig. 11)."""
    robot = scenario.robot
    sequence = tuple(_get(result, "sequence"))
    tau = np.asarray(_get(result, "tau"), float)
    delta = np.asarray(_get(result, "delta"), float)
    reference = None
    if trajectory is None and not isinstance(result, dict):
        trajectory = result.trajectory
    if trajectory is None:
        trajectory, reference = fitted_trajectory(scenario, trace, tau, delta, sequence=sequence, substeps=substeps,
                                                  smoothing_sigma=smoothing_sigma)
    t_fit, X = trajectory.grid_states()
    nv = robot.nv
    q_meas = robot.measured_to_model(np.asarray(trace.q, float))
    data = ViewData(
        t_meas=np.asarray(trace.t, float), q_meas=q_meas, tip_meas=robot.tip_positions(q_meas),
        t_fit=t_fit, q_fit=X[:, :nv], qd_fit=X[:, nv:], tip_fit=robot.tip_positions(X[:, :nv]),
        features=_as_features(result), sequence=sequence,
        angles_deg={name: float(m.angle_deg) for name, m in scenario.modes.items()},
        tau=tau, tau0=np.asarray(_get(result, "tau0"), float), tau_std=np.asarray(_get(result, "tau_std"), float),
        joint_names=tuple(robot.joint_names), meta=dict(meta or {}))
    if truth is not None:
        data.truth = truth if isinstance(truth, dict) else truth.to_dict()
    if initial:
        try:
            tr0, reference = fitted_trajectory(scenario, trace, data.tau0, _get(result, "delta0"), sequence=sequence,
                                               substeps=substeps, smoothing_sigma=smoothing_sigma,
                                               reference=reference)
            t0, X0 = tr0.grid_states()
            data.t_init, data.q_init, data.tip_init = t0, X0[:, :nv], robot.tip_positions(X0[:, :nv])
        except (ValueError, FloatingPointError) as exc:  # an initial guess that cannot be simulated: skip it
            warnings.warn(f"initial guess not shown: {exc}", stacklevel=2)
    if reference is None:
        from featloc.estimation.reference import make_reference

        sigma = scenario.measurement.smoothing_sigma if smoothing_sigma is None else smoothing_sigma
        reference = make_reference(trace, robot, smoothing_sigma=sigma,
                                   measured_joints=scenario.measurement.measured_joints)
    with contextlib.suppress(Exception):  # velocities are a nicety for the figures
        data.qd_meas = np.asarray(reference(data.t_meas), float).reshape(data.t_meas.size, -1)[:, nv:]
    return data


def load_view_data(result_json, *, scenario=None, trace=None, truth=None, substeps=None) -> tuple[object, ViewData]:
    """Read a result JSON and rebuild what the view needs: ``(scenario, ViewData)``.

    The JSON written by ``featloc report`` records its inputs (``"inputs": {"scenario", "trace", "truth",
    "substeps", "smoothing_sigma"}``); a JSON from ``featloc localize --json`` does not, so ``scenario`` and
    ``trace`` must be given.  Explicit arguments override the recorded inputs.
    """
    from featloc.io.files import read_trace
    from featloc.io.scenario_toml import load_scenario

    path = Path(result_json)
    try:
        result = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not a JSON file: {exc}") from None
    for key in ("sequence", "tau", "delta", "features"):
        if key not in result:
            raise ValueError(f"{path}: key {key!r} missing: not a featloc result JSON")
    inputs = result.get("inputs") or {}

    def resolve(given, key):
        if given is not None:
            return given
        rec = inputs.get(key)
        if rec is None:
            return None
        p = Path(rec)
        return p if p.is_absolute() else (path.parent / p)

    scenario, trace, truth = resolve(scenario, "scenario"), resolve(trace, "trace"), resolve(truth, "truth")
    if scenario is None or trace is None:
        raise ValueError(f"{path}: the result does not record its scenario and trace (it was not written by "
                         "'featloc report'): pass --scenario SCENARIO.toml --trace TRACE.csv")
    sc = load_scenario(scenario) if isinstance(scenario, (str, Path)) else scenario
    # a bag with several JointState topics: the topic the report read is recorded with its inputs
    tr = read_trace(trace, sc.robot, topic=inputs.get("topic")) if isinstance(trace, (str, Path)) else trace
    if isinstance(truth, (str, Path)):
        truth = json.loads(Path(truth).read_text(encoding="utf-8"))
    sub = substeps if substeps is not None else int(inputs.get("substeps", DEFAULT_SUBSTEPS))
    data = view_data(sc, tr, result, truth=truth, substeps=sub, smoothing_sigma=inputs.get("smoothing_sigma"),
                     initial=False, meta={"result": str(path)})
    return sc, data


# ------------------------------------------------------------------------------------------------------------
# Meshcat
# ------------------------------------------------------------------------------------------------------------


@contextlib.contextmanager
def meshcat_visualizer():
    """A ``meshcat.Visualizer`` with its own zmq/websocket server subprocess on localhost, shut down on exit."""
    import meshcat

    with contextlib.redirect_stdout(_Discard()):  # meshcat prints the URL itself; callers print it
        vis = meshcat.Visualizer()
    try:
        yield vis
    finally:
        close_visualizer(vis)


class _Discard:
    def write(self, s):
        return len(s)

    def flush(self):
        pass


def close_visualizer(vis) -> None:
    """Close the client socket and end the server subprocess that ``meshcat.Visualizer()`` started."""
    window = vis.window
    with contextlib.suppress(Exception):
        window.zmq_socket.close(linger=0)
    proc = getattr(window, "server_proc", None)
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait(timeout=10)
    if proc is not None:
        for stream in (proc.stdout, proc.stderr):
            with contextlib.suppress(Exception):
                stream.close()


def _rot_y(angle: float) -> np.ndarray:
    """Rotation matrix about +y by ``angle`` (rad)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _transform(R=None, p=None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if p is not None:
        T[:3, 3] = p
    return T


def _robot_visualizer(robot):
    """A Pinocchio ``MeshcatVisualizer`` of the robot's reduced model with its visual geometry; links without
    visuals get cylinders between joints and a sphere at the tip, colourless geometry gets a palette colour."""
    import pinocchio as pin
    from pinocchio.visualize import MeshcatVisualizer

    urdf = str(robot.urdf_path)
    pkg = [str(Path(urdf).parent), str(Path(urdf).parent.parent)]
    visual = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            full = pin.buildModelFromUrdf(urdf)
            visual = pin.buildGeomFromUrdf(full, urdf, pin.GeometryType.VISUAL, package_dirs=pkg)
    except Exception as exc:  # noqa: BLE001 - missing meshes etc.: fall back to simple shapes
        warnings.warn(f"{urdf}: visual geometry not loaded ({exc}); showing simple shapes", stacklevel=2)
        full, visual = pin.buildModelFromUrdf(urdf), None
    if robot.locked_joints and visual is not None:
        q_ref = pin.neutral(full)
        ids = []
        for name, v in robot.locked_joints.items():
            jid = full.getJointId(name)
            q_ref[full.joints[jid].idx_q] = v
            ids.append(jid)
        _, visuals = pin.buildReducedModel(full, [visual], sorted(ids), q_ref)
        visual = visuals[0]
    model = robot.model
    if visual is None:
        visual = pin.GeometryModel()
    _add_simple_shapes(model, visual, robot)
    for k, g in enumerate(visual.geometryObjects):
        c = np.asarray(g.meshColor, float)
        if c[3] < 0.05 or (not g.overrideMaterial and np.allclose(c[:3], 0.0)):
            g.meshColor = np.array(_PALETTE[k % len(_PALETTE)])
    return MeshcatVisualizer(model, pin.GeometryModel(), visual)


def _add_simple_shapes(model, visual, robot) -> None:
    """Cylinders from each joint to its children (or the tip) for joints whose body has no visual geometry."""
    import coal
    import pinocchio as pin

    has_visual = {g.parentJoint for g in visual.geometryObjects}
    tip = model.frames[robot.tip_frame_id]
    radius = max(float(getattr(robot, "tip_radius", 0.0)), 0.004)
    for j in range(1, model.njoints):
        if j in has_visual:
            continue
        ends = [model.jointPlacements[c].translation for c in range(1, model.njoints) if model.parents[c] == j]
        if tip.parentJoint == j:
            ends.append(tip.placement.translation)
        for e, local in enumerate(ends):
            length = float(np.linalg.norm(local))
            if length < 1e-6:
                continue
            R = pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), local / length).matrix()
            g = pin.GeometryObject(f"{model.names[j]}_link{e}", j, pin.SE3(R, 0.5 * local),
                                   coal.Cylinder(0.006, length))
            g.meshColor = np.array(_PALETTE[j % len(_PALETTE)])
            visual.addGeometryObject(g)
    tip_has_visual = any(g.parentFrame == robot.tip_frame_id for g in visual.geometryObjects)
    if not tip_has_visual and tip.parentJoint not in has_visual:
        g = pin.GeometryObject("tip_sphere", tip.parentJoint, tip.placement, coal.Sphere(radius))
        g.meshColor = np.array([0.85, 0.15, 0.15, 1.0])
        visual.addGeometryObject(g)


def _strip(vis, p0, p1, color, opacity, width=0.03, thickness=0.0015, drop=0.0):
    """A thin box (a surface strip from y = 1 mm to 1 mm + ``width``, behind the paths seen from -y) from p0 to
    p1 in the x-z plane, its top face ``drop`` below the line."""
    import meshcat.geometry as g

    d = np.asarray(p1, float) - np.asarray(p0, float)
    length = float(np.hypot(*d))
    if length < 1e-9:
        return
    angle = math.atan2(d[1], d[0])
    mid = 0.5 * (np.asarray(p0) + np.asarray(p1))
    vis.set_object(g.Box([length, width, thickness]),
                   g.MeshLambertMaterial(color=color, opacity=opacity, transparent=opacity < 1.0))
    # rotation about +y by -angle takes +x towards +z by angle; the strip's top face is the surface line
    n = np.array([-math.sin(angle), math.cos(angle)])
    centre = mid - (0.5 * thickness + drop) * n
    vis.set_transform(_transform(_rot_y(-angle), [centre[0], 0.001 + 0.5 * width, centre[1]]))


def _points(P) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(P, np.float32).T)


def _colours(n: int, colour: int) -> np.ndarray:
    """Per-vertex colours (3, n) for meshcat points (its PointsMaterial uses vertex colours only)."""
    rgb = np.array([(colour >> 16) & 255, (colour >> 8) & 255, colour & 255], np.float32) / 255.0
    return np.ascontiguousarray(np.repeat(rgb[:, None], n, axis=1))


def build_scene(vis, robot, data: ViewData, *, animate: bool = True, camera: bool = True) -> list[str]:
    """Draw ``data`` into the meshcat visualizer ``vis``; returns the scene paths created (under /meshcat)."""
    import meshcat.geometry as g

    root = vis[ROOT]
    root.delete()
    centre, _ = scene_centre(data)
    root.set_transform(_transform(p=-centre))  # orbit about the traced region (see set_camera)
    names: list[str] = []

    def node(path):
        names.append(f"{ROOT}/{path}")
        return root[path]

    viz = _robot_visualizer(robot)
    viz.initViewer(viewer=root)
    viz.loadViewerModel(rootNodeName="robot")
    names.extend(f"{ROOT}/{viz.getViewerNodeName(gobj, _visual_type())}" for gobj in viz.visual_model.geometryObjects)
    viz.display(data.q_meas[0])

    # dense points read as thick lines (WebGL draws Line objects 1 pixel wide)
    node("measured_tip_path").set_object(g.Points(g.PointsGeometry(_points(data.tip_meas + [0, 5e-4, 0]),
                                                                  _colours(len(data.tip_meas), C_MEASURED)),
                                                  g.PointsMaterial(size=0.0009, color=C_MEASURED)))
    node("fitted_tip_path").set_object(g.Points(g.PointsGeometry(_points(data.tip_fit - [0, 5e-4, 0]),
                                                                _colours(len(data.tip_fit), C_FITTED)),
                                                g.PointsMaterial(size=0.0012, color=C_FITTED)))
    for k, f in enumerate(data.features):
        x, z = f["position"]
        sx, sz = (float(v) for v in f["position_std"])
        base = f"features/feature_{k + 1}"
        node(base).set_transform(_transform(p=[x, 0.0, z]))
        node(f"{base}/estimate").set_object(g.Sphere(0.002), g.MeshLambertMaterial(color=C_FEATURE))
        # 1-sigma extent; floored at 0.3 mm so that a tiny standard error stays visible
        radii = [max(sx, 3e-4), 0.002, max(sz, 3e-4)] if np.all(np.isfinite([sx, sz])) else [3e-4, 0.002, 3e-4]
        node(f"{base}/std").set_object(g.Ellipsoid(radii), g.MeshLambertMaterial(color=C_FEATURE, opacity=0.35,
                                                                                 transparent=True))
    surf = data.surface()
    for i in range(len(surf) - 1):
        _strip(node(f"surface/segment_{i}"), surf[i], surf[i + 1], C_SURFACE, 0.85)
    if data.truth is not None:
        for k, p in enumerate(np.asarray(data.truth.get("positions", []), float).reshape(-1, 2)):
            node(f"truth/features/feature_{k + 1}").set_object(g.Sphere(0.0012), g.MeshLambertMaterial(color=C_TRUTH))
            root[f"truth/features/feature_{k + 1}"].set_transform(_transform(p=[p[0], 0.0, p[1]]))
        ts = data.truth_surface()
        if ts is not None:
            for i in range(len(ts) - 1):
                _strip(node(f"truth/surface/segment_{i}"), ts[i], ts[i + 1], C_TRUTH, 0.45, width=0.034,
                       thickness=0.001, drop=4e-4)
    vis["/Grid"].set_property("visible", False)
    vis["/Axes"].set_property("visible", False)
    vis["/Background"].set_property("top_color", [0.97, 0.97, 0.99])
    vis["/Background"].set_property("bottom_color", [0.78, 0.80, 0.85])
    if camera:
        set_camera(vis, data)
    if animate:
        play_trace(vis, viz, data)
    return names


def _visual_type():
    import pinocchio as pin

    return pin.GeometryType.VISUAL


def scene_centre(data: ViewData) -> tuple[np.ndarray, float]:
    """Centre and size of the region shown: the tip paths and the robot's base (the world origin)."""
    pts = np.vstack((data.tip_meas, [[0.0, 0.0, 0.0]]))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return 0.5 * (lo + hi), float(max(hi[0] - lo[0], hi[2] - lo[2], 0.05))


def set_camera(vis, data: ViewData) -> None:
    """Look at the traced region from -y (the x-z plane face on, slightly from above), z up.  Meshcat's orbit
    controls turn about the viewer's origin, so :func:`build_scene` shifts the ``featloc`` root by -centre."""
    _, span = scene_centre(data)
    cam = vis["/Cameras/default/rotated/<object>"]
    # the camera's 'rotated' frame is three.js's (y up): (x, y, z)_three = (x, z, -y)_world
    cam.set_property("position", [0.0, 0.25 * span, 1.6 * span])  # from -y, about 9 degrees above
    cam.set_property("near", 0.001)
    cam.set_property("far", 100.0)


def play_trace(vis, viz, data: ViewData, frames: int = ANIMATION_FRAMES, seconds: float = PLAYBACK_SECONDS) -> None:
    """The measured trace as a Meshcat animation of the robot and the tip marker (slowed to ``seconds``)."""
    import pinocchio as pin
    from meshcat.animation import Animation

    n = data.t_meas.size
    idx = np.unique(np.linspace(0, n - 1, min(frames, n)).round().astype(int))
    fps = max(1, int(round(idx.size / seconds)))
    anim = Animation(default_framerate=fps)
    model, gdata = viz.model, viz.data
    vmodel, vdata = viz.visual_model, viz.visual_data
    for frame, i in enumerate(idx):
        pin.forwardKinematics(model, gdata, data.q_meas[i])
        pin.updateGeometryPlacements(model, gdata, vmodel, vdata)
        with anim.at_frame(vis, frame) as fr:
            for gobj in vmodel.geometryObjects:
                M = vdata.oMg[vmodel.getGeometryId(gobj.name)]
                T = M.homogeneous.copy()
                T[:3, :3] = T[:3, :3] * np.asarray(gobj.meshScale)[None, :]
                fr[f"{ROOT}/{viz.getViewerNodeName(gobj, pin.GeometryType.VISUAL)}"].set_transform(T)
    # Visualizer paths are relative to /meshcat: the animation's are too
    vis.set_animation(anim, play=True, repetitions=1000)  # meshcat has no "forever"; 1000 loops


def static_html(robot, data: ViewData, *, animate: bool = True) -> str:
    """A self-contained HTML page of the scene (three.js and the scene inlined: works offline, no server)."""
    with meshcat_visualizer() as vis:
        build_scene(vis, robot, data, animate=animate)
        html = vis.static_html()
    return html


def write_static_html(path, robot, data: ViewData, *, animate: bool = True) -> Path:
    from featloc.io.atomic import atomic_write_text

    return atomic_write_text(path, static_html(robot, data, animate=animate))


# ------------------------------------------------------------------------------------------------------------
# Headless Chromium (to look at pages without a display; used by the browser test)
# ------------------------------------------------------------------------------------------------------------

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def chromium_executable() -> str | None:
    """Path of a Chromium/Chrome binary (``$FEATLOC_CHROMIUM`` first), or None."""
    import os
    import shutil

    env = os.environ.get("FEATLOC_CHROMIUM")
    if env:
        return shutil.which(env) or (env if Path(env).is_file() else None)
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found
    return None


def _chromium(args: list[str], timeout: float) -> bytes:
    import subprocess
    import tempfile

    exe = chromium_executable()
    if exe is None:
        raise FileNotFoundError("chromium not found (Debian: apt-get install chromium; or set FEATLOC_CHROMIUM)")
    with tempfile.TemporaryDirectory(prefix="featloc-chromium-") as profile:
        cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--hide-scrollbars",
               f"--user-data-dir={profile}", *args]
        proc = subprocess.run(cmd, capture_output=True, timeout=timeout, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"chromium failed ({proc.returncode}): {proc.stderr.decode(errors='replace')[-800:]}")
    return proc.stdout


def _url(page) -> str:
    page = str(page)
    return page if "://" in page else Path(page).resolve().as_uri()


def chromium_screenshot(page, png, *, size=(1200, 800), budget_ms: int = 4000, timeout: float = 90.0) -> Path:
    """Render ``page`` (a file or URL) with headless Chromium (software WebGL) to the PNG ``png``."""
    png = Path(png).resolve()
    png.parent.mkdir(parents=True, exist_ok=True)
    _chromium([f"--window-size={size[0]},{size[1]}", f"--virtual-time-budget={budget_ms}",
               f"--screenshot={png}", _url(page)], timeout)
    if not png.is_file():
        raise RuntimeError(f"chromium wrote no screenshot {png}")
    return png


def chromium_dom(page, *, budget_ms: int = 3000, timeout: float = 90.0) -> str:
    """The page's DOM after its scripts ran (Meshcat's controls list every scene object by name)."""
    return _chromium([f"--virtual-time-budget={budget_ms}", "--dump-dom", _url(page)], timeout).decode(
        "utf-8", errors="replace")
