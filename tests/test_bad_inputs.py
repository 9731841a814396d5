"""A catalog of bad inputs: every one must fail with one specific line (file, key or column, what was
expected), exit status 2 from the CLI, no output left behind and the inputs unchanged.

Each case runs through ``featloc.cli.main`` (and, where natural, the Python API).  The working folder holds a
copy of the ledge scenario, its desired trajectory and a short simulated trace (0.1 s, impulses at 0.03 and
0.06 s); a snapshot of every file's bytes is compared before and after the failed command.
"""

from __future__ import annotations

import math
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from featloc.cli.main import main
from featloc.io.files import read_trace, write_trace
from featloc.io.scenario_toml import load_scenario
from featloc.io.trace import TraceError, TraceWarning
from featloc.model.scenario import ScenarioError
from featloc.simulation.simulate import simulate_trace

ROOT = Path(__file__).resolve().parent.parent
SCEN_DIR = ROOT / "examples" / "scenarios"
SCEN = "ledge_finger3r.toml"
TAU0 = "0.03,0.06"


@pytest.fixture(scope="module")
def short_trace_text(ledge) -> str:
    """A good 0.1 s trace (101 samples) of the ledge scenario, as CSV text."""
    import tempfile

    trace, _ = simulate_trace(ledge, [0.03, 0.06], tf=0.1)
    with tempfile.TemporaryDirectory() as d:
        write_trace(Path(d) / "t.csv", trace)
        return (Path(d) / "t.csv").read_text()


@pytest.fixture
def work(tmp_path, short_trace_text) -> Path:
    shutil.copy(SCEN_DIR / SCEN, tmp_path / SCEN)
    shutil.copy(SCEN_DIR / "qd.csv", tmp_path / "qd.csv")
    (tmp_path / "good.csv").write_text(short_trace_text)
    return tmp_path


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


OUTPUTS = ("out.json", "out.png", "report", "trace_out.csv", "truth.json")


def run_bad(work: Path, argv: list[str], capsys, *, command: str | None = None) -> str:
    """Run the CLI on ``argv`` in ``work``; assert exit 2, one stderr line, no outputs, inputs unchanged.

    Returns the message (the stderr line without the ``featloc CMD: error:`` prefix)."""
    before = snapshot(work)
    capsys.readouterr()
    code = main(argv)
    captured = capsys.readouterr()
    err = captured.err.strip()
    command = command or argv[0]
    assert code == 2, (code, captured.out, captured.err)
    assert "Traceback" not in captured.err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got: {captured.err!r}"
    prefix = f"featloc {command}: error: "
    assert lines[0].startswith(prefix), lines[0]
    for name in OUTPUTS:
        assert not (work / name).exists(), f"{name} was created by a failed command"
    assert snapshot(work) == before, "inputs were modified or files were left behind"
    return lines[0][len(prefix):]


def localize_argv(work: Path, trace: str = "good.csv", scenario: str = SCEN, tau0: str = TAU0,
                  extra: tuple[str, ...] = ()) -> list[str]:
    return ["localize", str(work / scenario), str(work / trace), "--tau0", tau0, *extra,
            "--json", str(work / "out.json"), "--plot", str(work / "out.png")]


# --------------------------------------------------------------------------------------------------------
# Traces
# --------------------------------------------------------------------------------------------------------


def _lines(text: str) -> list[str]:
    return text.strip().splitlines()


def _set_cell(text: str, row: int, col: int, value: str) -> str:
    lines = _lines(text)
    cells = lines[row].split(",")
    cells[col] = value
    lines[row] = ",".join(cells)
    return "\n".join(lines) + "\n"


def _drop_column(text: str, col: int) -> str:
    return "\n".join(",".join(c for k, c in enumerate(ln.split(",")) if k != col) for ln in _lines(text)) + "\n"


def _add_column(text: str, name: str) -> str:
    lines = _lines(text)
    return "\n".join([lines[0] + "," + name] + [ln + ",0.1" for ln in lines[1:]]) + "\n"


def _rename_header(text: str, header: str) -> str:
    lines = _lines(text)
    return "\n".join([header] + lines[1:]) + "\n"


def _swap_rows(text: str, a: int, b: int) -> str:
    lines = _lines(text)
    lines[a], lines[b] = lines[b], lines[a]
    return "\n".join(lines) + "\n"


def _duplicate_time(text: str, row: int) -> str:
    lines = _lines(text)
    t_prev = lines[row - 1].split(",")[0]
    cells = lines[row].split(",")
    cells[0] = t_prev
    lines[row] = ",".join(cells)
    return "\n".join(lines) + "\n"


# (id, make(text) -> bad text, substrings the message must contain besides the file name)
TRACE_CASES = [
    ("empty", lambda s: "", ["empty file"]),
    ("blank-and-comments", lambda s: "# nothing\n\n#\n", ["empty file (only blank or comment lines)"]),
    ("header-only", lambda s: _lines(s)[0] + "\n", ["only 0 sample(s); at least 4 are needed"]),
    ("one-sample", lambda s: "\n".join(_lines(s)[:2]) + "\n", ["only 1 sample(s); at least 4 are needed"]),
    ("nan-angle", lambda s: _set_cell(s, 3, 2, "nan"), ["row 3 (line 4)", "column 'joint2'", "non-finite value nan"]),
    ("inf-angle", lambda s: _set_cell(s, 5, 1, "inf"), ["row 5 (line 6)", "column 'joint1'", "non-finite value inf"]),
    ("nan-time", lambda s: _set_cell(s, 7, 0, "nan"), ["row 7 (line 8)", "column 't'", "non-finite"]),
    ("duplicate-time", lambda s: _duplicate_time(s, 4), ["row 4 (line 5)", "column 't'", "duplicate time",
                                                         "strictly increasing"]),
    ("time-backwards", lambda s: _swap_rows(s, 10, 11), ["row 11 (line 12)", "column 't'", "time goes backwards",
                                                         "strictly increasing"]),
    ("two-joints", lambda s: _drop_column(s, 3), ["expected 3 joint columns", "joint1, joint2, joint3",
                                                  "missing column(s) for joint(s) joint3"]),
    ("four-joints", lambda s: _add_column(s, "joint4"), ["unknown joint column 'joint4'", "joint1, joint2, joint3"]),
    ("generic-two-joints", lambda s: _rename_header(_drop_column(s, 3), "t,q1,q2"),
     ["expected 3 joint columns", "got 2 (q1, q2)"]),
    ("misspelt-joint", lambda s: _rename_header(s, "t,joint1,joint2,jiont3"),
     ["unknown joint column 'jiont3'", "did you mean 'joint3'"]),
    ("bad-time-header", lambda s: _rename_header(s, "time_s,joint1,joint2,joint3"),
     ["bad header on line 1", "first column must be 't'"]),
    ("text-value", lambda s: _set_cell(s, 2, 3, "abc"), ["row 2 (line 3)", "column 'joint3'", "cannot parse 'abc'"]),
    ("ragged-row", lambda s: _set_cell(s, 6, 3, "1,2"), ["row 6 (line 7)", "expected 4 values", "got 5"]),
]


@pytest.mark.parametrize("make, expected", [c[1:] for c in TRACE_CASES], ids=[c[0] for c in TRACE_CASES])
def test_bad_trace_cli_and_api(work, capsys, ledge, short_trace_text, make, expected):
    bad = work / "bad.csv"
    bad.write_text(make(short_trace_text))
    msg = run_bad(work, localize_argv(work, "bad.csv"), capsys)
    assert msg.startswith(f"{bad}: "), msg
    for part in expected:
        assert part in msg, (part, msg)
    before = bad.read_bytes()
    with pytest.raises(TraceError) as info:
        read_trace(bad, ledge.robot)
    assert str(info.value) == msg
    assert bad.read_bytes() == before


@pytest.mark.parametrize("command", ["detect", "report"])
def test_bad_trace_other_commands(work, capsys, short_trace_text, command):
    """The same trace errors stop ``detect`` and ``report`` before anything is written."""
    bad = work / "bad.csv"
    bad.write_text(_set_cell(short_trace_text, 3, 2, "nan"))
    argv = [command, str(work / SCEN), str(bad)]
    argv += ["--json", str(work / "out.json")] if command == "detect" else ["--out", str(work / "report"), "--quiet"]
    msg = run_bad(work, argv, capsys)
    assert msg == f"{bad}: row 3 (line 4), column 'joint2': non-finite value nan"


def test_missing_trace_file(work, capsys, ledge):
    msg = run_bad(work, localize_argv(work, "nope.csv"), capsys)
    assert msg == f"{work / 'nope.csv'}: file not found"
    with pytest.raises(TraceError, match="nope.csv: file not found"):
        read_trace(work / "nope.csv", ledge.robot)


def test_trace_is_a_directory(work, capsys):
    (work / "dir.csv").mkdir()
    msg = run_bad(work, localize_argv(work, "dir.csv"), capsys)
    assert msg == f"{work / 'dir.csv'}: is a directory, not a file"


def test_npz_trace_with_nan(work, capsys, ledge):
    t = np.linspace(0.0, 0.1, 20)
    q = np.zeros((20, 3))
    q[4, 1] = np.nan
    np.savez(work / "bad.npz", t=t, q=q)
    msg = run_bad(work, localize_argv(work, "bad.npz"), capsys)
    assert msg == f"{work / 'bad.npz'}: row 5, column 'q2': non-finite value nan"


def test_npz_trace_wrong_shape(work, capsys):
    np.savez(work / "bad.npz", t=np.linspace(0.0, 0.1, 20), q=np.zeros((19, 3)))
    msg = run_bad(work, localize_argv(work, "bad.npz"), capsys)
    assert msg == f"{work / 'bad.npz'}: array 'q' must have shape (N, n) with N = len(t) = 20, got (19, 3)"


def _degrees(text: str) -> tuple[list[str], list[str]]:
    """The trace's lines and its data rows with the angles converted to degrees."""
    lines = _lines(text)
    cells = [ln.split(",") for ln in lines[1:]]
    rows = [",".join([c[0]] + [repr(math.degrees(float(v))) for v in c[1:]]) for c in cells]
    return lines, rows


def test_degrees_warn_api(work, ledge, short_trace_text):
    """Angles in degrees load (a warning, not an error) and the warning names the file and the threshold."""
    lines, rows = _degrees(short_trace_text)
    deg = work / "deg.csv"
    deg.write_text("\n".join([lines[0], *rows]) + "\n")
    before = deg.read_bytes()
    with pytest.warns(TraceWarning, match=r"deg\.csv: joint angles reach .*look like degrees.*radians"):
        trace = read_trace(deg, ledge.robot)
    assert trace.n_samples == len(rows)
    assert deg.read_bytes() == before


def test_degrees_warn_cli(work, capsys, short_trace_text):
    """Through the CLI the warning is printed; here the run then stops on a wrong --tau0 count (fast)."""
    lines, rows = _degrees(short_trace_text)
    (work / "deg.csv").write_text("\n".join([lines[0], *rows]) + "\n")
    with pytest.warns(TraceWarning, match="look like degrees"):
        msg = run_bad(work, localize_argv(work, "deg.csv", tau0="0.05"), capsys)
    assert "expected 2 impulse times" in msg


def test_good_trace_has_no_warning(work, ledge):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_trace(work / "good.csv", ledge.robot)


# --------------------------------------------------------------------------------------------------------
# Scenarios
# --------------------------------------------------------------------------------------------------------


def _edit(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


BAD_URDF = '<?xml version="1.0"?>\n<robot name="broken">\n  <link name="base"\n</robot>\n'

# (id, edit(toml text) -> bad text, message must start with "<file>: " + this prefix, other substrings)
SCENARIO_CASES = [
    ("missing-name", lambda s: _edit(s, 'name = "ledge-finger3r"\n', ""), "name: missing required key", []),
    ("missing-robot-table", lambda s: _edit(s, '[robot]\nurdf = "finger3r"', '[robotx]\nurdf = "finger3r"'),
     "robotx: unknown key", ["did you mean 'robot'"]),
    ("missing-kp", lambda s: _edit(s, "kp = [1.0, 0.6, 0.3]\n", ""), "[controller] kp: missing required key", []),
    ("unknown-key", lambda s: _edit(s, "kp = [", "kpp = ["), "[controller] kpp: unknown key",
     ["did you mean 'kp'", "allowed keys in [controller]: kind, kp, kd"]),
    ("unknown-mode-key", lambda s: _edit(s, "angle_deg = 36.9", "angle = 36.9"), "[modes.slope] angle: unknown key",
     ["angle_deg"]),
    ("unknown-controller-kind", lambda s: _edit(s, 'kind = "joint_pd"', 'kind = "torque"'), "[controller] kind:",
     ["joint_pd"]),
    ("sequence-unknown-mode", lambda s: _edit(s, '["flat", "slope", "flat"]', '["flat", "slop", "flat"]'),
     "[features] sequence: entry 2 'slop' is not a mode", ["did you mean 'slope'", "flat, slope"]),
    ("default-unknown-mode", lambda s: _edit(s, 'default = "flat"', 'default = "flot"'), "[features] default:",
     ["'flot'", "flat"]),
    ("kp-short", lambda s: _edit(s, "kp = [1.0, 0.6, 0.3]", "kp = [1.0, 0.6]"), "[controller] kp: expected 3 numbers",
     ["one per free joint: joint1, joint2, joint3", "got 2"]),
    ("kd-long", lambda s: _edit(s, "kd = [0.004, 0.002, 0.001]", "kd = [0.004, 0.002, 0.001, 0.1]"),
     "[controller] kd: expected 3 numbers", ["got 4"]),
    ("damping-short", lambda s: _edit(s, "damping = [0.0005, 0.0003, 0.0001]", "damping = [0.0005]"),
     "[robot] damping: expected 3 numbers", ["got 1"]),
    ("kp-negative", lambda s: _edit(s, "kp = [1.0, 0.6, 0.3]", "kp = [1.0, -0.6, 0.3]"), "[controller] kp:",
     [">= 0"]),
    ("kp-string", lambda s: _edit(s, "kp = [1.0, 0.6, 0.3]", 'kp = "1.0, 0.6, 0.3"'), "[controller] kp:",
     ["expected a list of gains", "joint1, joint2, joint3"]),
    ("missing-urdf", lambda s: _edit(s, 'urdf = "finger3r"', 'urdf = "nope.urdf"'), "[robot] urdf:", ["nope.urdf"]),
    ("malformed-urdf", lambda s: _edit(s, 'urdf = "finger3r"', 'urdf = "bad.urdf"'), "[robot] urdf:", ["bad.urdf"]),
    ("missing-tip-frame", lambda s: _edit(s, 'tip_frame = "tip"', 'tip_frame = "fingertip"'), "[robot] tip_frame:",
     ["fingertip"]),
    ("unknown-locked-joint", lambda s: _edit(s, "locked_joints = {}", "locked_joints = {joint9 = 0.1}"),
     "[robot] locked_joints:", ["joint9"]),
    ("missing-desired", lambda s: _edit(s, 'desired = "qd.csv"', 'desired = "nope_qd.csv"'),
     "[controller] desired:", ["nope_qd.csv", "file not found"]),
    ("tau-outside", lambda s: _edit(s, "tau = [0.247, 0.329]", "tau = [0.247, 0.5]"), "[simulation] tau:",
     ["0.5"]),
    ("toml-syntax", lambda s: _edit(s, "kp = [1.0, 0.6, 0.3]", "kp = [1.0, 0.6, 0.3"), "TOML syntax error",
     ["line"]),
]


@pytest.mark.parametrize("edit, prefix, expected", [c[1:] for c in SCENARIO_CASES],
                         ids=[c[0] for c in SCENARIO_CASES])
def test_bad_scenario_cli_and_api(work, capsys, edit, prefix, expected):
    (work / "bad.urdf").write_text(BAD_URDF)
    bad = work / "bad.toml"
    bad.write_text(edit((work / SCEN).read_text()))
    msg = run_bad(work, localize_argv(work, scenario="bad.toml"), capsys)
    assert msg.startswith(f"{bad}: {prefix}"), msg
    for part in expected:
        assert part in msg, (part, msg)
    with pytest.raises(ScenarioError) as info:
        load_scenario(bad)
    assert str(info.value) == msg


def test_bad_desired_csv(work, capsys):
    """An error inside the desired trajectory names the scenario, the key, the CSV, the row and the column."""
    text = (work / "qd.csv").read_text()
    (work / "qd.csv").write_text(_set_cell(text, 2, 2, "nan"))
    msg = run_bad(work, localize_argv(work), capsys)
    assert msg.startswith(f"{work / SCEN}: [controller] desired: "), msg
    assert "qd.csv: row 2 (line 3), column 'joint2': non-finite value nan" in msg


def test_missing_scenario_file(work, capsys):
    msg = run_bad(work, localize_argv(work, scenario="nope.toml"), capsys)
    assert str(work / "nope.toml") in msg
    assert "not found" in msg or "No such file" in msg


@pytest.mark.parametrize("command", ["simulate", "detect", "report"])
def test_bad_scenario_other_commands(work, capsys, command):
    bad = work / "bad.toml"
    bad.write_text(_edit((work / SCEN).read_text(), "kp = [1.0, 0.6, 0.3]", "kp = [1.0, 0.6]"))
    argv = {"simulate": ["simulate", str(bad), "--out", str(work / "trace_out.csv"),
                         "--truth", str(work / "truth.json")],
            "detect": ["detect", str(bad), str(work / "good.csv"), "--json", str(work / "out.json")],
            "report": ["report", str(bad), str(work / "good.csv"), "--out", str(work / "report"), "--quiet"]}[command]
    msg = run_bad(work, argv, capsys)
    assert msg.startswith(f"{bad}: [controller] kp: expected 3 numbers"), msg


# --------------------------------------------------------------------------------------------------------
# Optimizer inputs
# --------------------------------------------------------------------------------------------------------

OPTIMIZER_CASES = [
    ("tau0-out-of-order", ["--tau0", "0.06,0.03"], ["strictly increasing", "[0.06, 0.03]"]),
    ("tau0-duplicated", ["--tau0", "0.05,0.05"], ["strictly increasing", "[0.05, 0.05]"]),
    ("tau0-after-horizon", ["--tau0", "0.03,0.2"], ["inside the horizon (0, 0.1)", "0.2"]),
    ("tau0-before-horizon", ["--tau0=-0.01,0.06"], ["inside the horizon (0, 0.1)", "-0.01"]),
    ("tau0-at-start", ["--tau0", "0,0.06"], ["inside the horizon (0, 0.1)"]),
    ("tau0-too-few", ["--tau0", "0.05"], ["expected 2 impulse times", "got 1"]),
    ("tau0-too-many", ["--tau0", "0.02,0.05,0.07"], ["expected 2 impulse times", "got 3"]),
    ("tau0-nan", ["--tau0", "nan,0.05"], ["finite"]),
    ("delta0-wrong-shape", ["--tau0", TAU0, "--delta0", "1,2"], ["delta0 must have shape (2, 3)", "got (1, 2)"]),
    ("delta0-one-impulse", ["--tau0", TAU0, "--delta0", "1,2,3"], ["delta0 must have shape (2, 3)", "got (1, 3)"]),
    ("delta0-nan", ["--tau0", TAU0, "--delta0", "nan,0,0;0,0,0"], ["delta0 contains non-finite values"]),
    ("loss-unknown", ["--tau0", TAU0, "--loss", "cauchy"], ["loss must be 'squared' or 'huber'", "'cauchy'"]),
]


@pytest.mark.parametrize("args, expected", [c[1:] for c in OPTIMIZER_CASES], ids=[c[0] for c in OPTIMIZER_CASES])
def test_bad_optimizer_inputs_cli(work, capsys, args, expected):
    argv = ["localize", str(work / SCEN), str(work / "good.csv"), *args,
            "--json", str(work / "out.json"), "--plot", str(work / "out.png")]
    msg = run_bad(work, argv, capsys)
    for part in expected:
        assert part in msg, (part, msg)


def test_bad_optimizer_inputs_api(work, ledge):
    from featloc.estimation.localization import localize

    trace = read_trace(work / "good.csv", ledge.robot)
    with pytest.raises(ValueError, match="strictly increasing"):
        localize(ledge, trace, [0.06, 0.03])
    with pytest.raises(ValueError, match=r"inside the horizon"):
        localize(ledge, trace, [0.03, 0.2])
    with pytest.raises(ValueError, match=r"delta0 must have shape \(2, 3\)"):
        localize(ledge, trace, [0.03, 0.06], np.zeros((1, 3)))


class _ReachedError(Exception):
    pass


def test_delta0_transposed_shape_is_rejected(work, ledge, monkeypatch):
    import featloc.estimation.localization as loc

    def reached(*args, **kwargs):
        raise _ReachedError("optimize() was reached with a delta0 of the wrong shape")

    monkeypatch.setattr(loc, "optimize", reached)
    trace = read_trace(work / "good.csv", ledge.robot)
    with pytest.raises(ValueError, match=r"delta0 must have shape \(2, 3\)"):
        loc.localize(ledge, trace, [0.03, 0.06], np.zeros((3, 2)))


def test_non_numeric_tau0_is_a_usage_error(work, capsys):
    before = snapshot(work)
    with pytest.raises(SystemExit) as info:
        main(localize_argv(work, tau0="0.03,abc"))
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--tau0: expected comma-separated numbers, got '0.03,abc'" in err
    assert snapshot(work) == before
