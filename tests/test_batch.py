"""``featloc batch``: inputs (folder, TOML/JSON/CSV manifests), resumption, process pool, Dask, summary.

A real detection + localization takes ~10 s per trace, so the tests use a cheap task (a module-level function,
importable by pool and Dask workers) or stub ``featloc.detection.detect``; the wiring of :func:`run_job`
(scenario, trace, JSON) is real.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from featloc import batch
from featloc.batch import BatchError, Job, discover, run_batch, summary_table
from featloc.estimation.problem import DEFAULT_SUBSTEPS

ROOT = Path(__file__).resolve().parent.parent
SCEN_DIR = ROOT / "examples" / "scenarios"


def fake_task(job, substeps=2):
    """Stand-in for run_job: converged, tau from the trace name, no computation; 'bad*' traces fail."""
    job = Job(**job) if isinstance(job, dict) else job
    if job.name.startswith("bad"):
        return batch._row(job, None, "error", "TraceError: broken"), None
    doc = {"tau": [0.1, 0.2], "converged": job.name != "slow", "features": [{}, {}],
           "batch": {"name": job.name, "elapsed_s": 0.01, "substeps": substeps}}
    return batch._row(job, doc, "ok"), json.dumps(doc)


def env_task(job, substeps=2):
    """Reports the worker's OPENBLAS_NUM_THREADS in the result (for the pool's math-library threads)."""
    job = Job(**job) if isinstance(job, dict) else job
    doc = {"tau": [], "converged": True, "features": [], "batch": {"blas": os.environ.get("OPENBLAS_NUM_THREADS")}}
    return batch._row(job, doc, "ok"), json.dumps(doc)


@pytest.fixture
def folder(tmp_path) -> Path:
    d = tmp_path / "runs"
    d.mkdir()
    shutil.copy(SCEN_DIR / "ledge_finger3r.toml", d / "scenario.toml")
    shutil.copy(SCEN_DIR / "qd.csv", d / "qd.csv")  # the desired trajectory: not a trace of the batch
    for name in ("a", "b"):
        (d / f"{name}.csv").write_text("t,q1,q2,q3\n0,0,0,0\n")
    return d


def test_discover_folder_skips_desired_trajectory(folder):
    jobs = discover(folder)
    assert [j.name for j in jobs] == ["a", "b"]
    assert all(Path(j.scenario) == (folder / "scenario.toml").absolute() for j in jobs)


def test_discover_manifests(tmp_path, folder):
    (tmp_path / "m.toml").write_text('scenario = "runs/scenario.toml"\n[[run]]\ntrace = "runs/a.csv"\n'
                                     '[[run]]\ntrace = "runs/b.csv"\nname = "second"\ntopic = "/js"\n')
    (tmp_path / "m.json").write_text(json.dumps([{"scenario": "runs/scenario.toml", "trace": "runs/a.csv"},
                                                 {"scenario": "runs/scenario.toml", "trace": "runs/b.csv",
                                                  "name": "second", "topic": "/js"}]))
    (tmp_path / "m.csv").write_text("scenario,trace,name,topic\nruns/scenario.toml,runs/a.csv,,\n"
                                    "runs/scenario.toml,runs/b.csv,second,/js\n")
    for m in ("m.toml", "m.json", "m.csv"):
        jobs = discover(tmp_path / m)
        assert [(j.name, j.topic) for j in jobs] == [("a", None), ("second", "/js")], m
        assert Path(jobs[1].trace) == (folder / "b.csv").absolute()


def test_discover_folder_bags_and_topic(tmp_path, folder):
    """A folder's ROS 1 *.bag files and ROS 2 bag folders are traces too; --topic goes to the bags only, a
    manifest entry's own topic wins, and a topic with no bag in the batch is an error."""
    (folder / "c.bag").write_bytes(b"")  # discovery does not open the bags
    (folder / "d").mkdir()
    (folder / "d" / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (folder / "notes").mkdir()  # a folder without metadata.yaml is not a bag
    assert [(j.name, j.topic) for j in discover(folder)] == [("a", None), ("b", None), ("c", None), ("d", None)]
    jobs = discover(folder, topic="/js")
    assert [(j.name, j.topic) for j in jobs] == [("a", None), ("b", None), ("c", "/js"), ("d", "/js")]
    assert Path(jobs[3].trace) == (folder / "d").absolute()
    (tmp_path / "m.csv").write_text("scenario,trace,topic\nruns/scenario.toml,runs/a.csv,\n"
                                    "runs/scenario.toml,runs/c.bag,/own\nruns/scenario.toml,runs/d,\n")
    assert [j.topic for j in discover(tmp_path / "m.csv", topic="/js")] == [None, "/own", "/js"]
    (tmp_path / "csv_only.csv").write_text("scenario,trace\nruns/scenario.toml,runs/a.csv\n")
    with pytest.raises(BatchError, match=r"csv_only\.csv: --topic /js given but none of its 1 trace\(s\) is a "
                                         r"ROS bag"):
        discover(tmp_path / "csv_only.csv", topic="/js")
    with pytest.raises(BatchError, match=r"--topic: expected a non-empty topic name"):
        discover(folder, topic="")
    (folder / "a.bag").write_bytes(b"")
    with pytest.raises(BatchError, match=r"traces a\.bag and a\.csv have the same result name 'a'"):
        discover(folder)


@pytest.mark.parametrize("name, text, match", [
    ("m.csv", "scenario,trace,colour\nx,y,z\n", r"m\.csv: line 1: unknown column 'colour'"),
    ("m.csv", "scenario,trace\nx\n", r"m\.csv: line 2: expected 2 values"),
    ("m.toml", "[[run]]\ntrace = 'a.csv'\n", r"m\.toml: \[\[run\]\] 1: missing scenario"),
    ("m.toml", "[[run]]\nscenario = 's.toml'\ntrace = 'x/a.csv'\n[[run]]\nscenario = 's.toml'\ntrace = 'y/a.csv'\n",
     r"m\.toml: \[\[run\]\] 2: result name 'a' is used twice \(also by \[\[run\]\] 1\)"),
    ("m.json", '[{"scenario": "s.toml", "trace": "a.csv", "seed": 1}]', r"m\.json: entry 1: unknown key 'seed'"),
    ("m.json", "[{", r"m\.json: not a JSON file"),
    ("m.yaml", "runs: []", r"m\.yaml: unknown manifest format '\.yaml'"),
])
def test_bad_manifests(tmp_path, name, text, match):
    (tmp_path / name).write_text(text)
    with pytest.raises(BatchError, match=match):
        discover(tmp_path / name)


def test_bad_folders(tmp_path, folder):
    with pytest.raises(BatchError, match="not found"):
        discover(tmp_path / "nope")
    (folder / "scenario.toml").unlink()
    with pytest.raises(BatchError, match=r"needs scenario\.toml next to the traces"):
        discover(folder)


def test_resumable_and_summary(folder, tmp_path):
    out = tmp_path / "out"
    s1 = run_batch(folder, out, workers=1, quiet=True, task=fake_task)
    assert (s1.ran, s1.skipped) == (2, 0)
    assert sorted(p.name for p in out.iterdir()) == ["a.json", "b.json", "summary.csv", "summary.json"]
    a_bytes = (out / "a.json").read_bytes()
    (out / "b.json").unlink()
    s2 = run_batch(folder, out, workers=1, quiet=True, task=fake_task)
    assert (s2.ran, s2.skipped) == (1, 1)
    assert [r["status"] for r in s2.rows] == ["skipped", "ok"]
    assert (out / "a.json").read_bytes() == a_bytes  # finished results are not rewritten
    (out / "a.json").write_text('{"tau": [0.1')  # a truncated result is run again
    s3 = run_batch(folder, out, workers=1, quiet=True, task=fake_task)
    assert [r["status"] for r in s3.rows] == ["ok", "skipped"]
    rows = json.loads((out / "summary.json").read_text())["runs"]
    assert [(r["name"], r["converged"], r["tau"], r["features"]) for r in rows] == \
        [("a", True, [0.1, 0.2], 2), ("b", True, [0.1, 0.2], 2)]
    table = summary_table(s3.rows)
    assert "0.1000, 0.2000" in table and "skipped" in table


def test_failures_are_reported_not_written(folder, tmp_path):
    (folder / "bad1.csv").write_text("t,q1\n")
    out = tmp_path / "out"
    s = run_batch(folder, out, workers=1, quiet=True, task=fake_task)
    assert [r["name"] for r in s.failed] == ["bad1"]
    assert not (out / "bad1.json").exists() and not s.all_converged
    assert "broken" in (out / "summary.csv").read_text()


@pytest.mark.slow
def test_process_pool(folder, tmp_path):
    s = run_batch(folder, tmp_path / "out", workers=2, quiet=True, task=fake_task)
    assert [r["status"] for r in s.rows] == ["ok", "ok"]


@pytest.mark.slow
def test_process_pool_single_threaded_blas(folder, tmp_path, monkeypatch):
    """Pool workers start with one OpenBLAS/OpenMP/MKL thread (unless the user set the variable); the parent's
    environment is left as it was."""
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    run_batch(folder, tmp_path / "out", workers=2, quiet=True, task=env_task)
    assert json.loads((tmp_path / "out" / "a.json").read_text())["batch"]["blas"] == "1"
    assert "OPENBLAS_NUM_THREADS" not in os.environ and os.environ["OMP_NUM_THREADS"] == "3"


@pytest.mark.dask
def test_dask_local_cluster(folder, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None,
                                  protocol="tcp://", host="127.0.0.1") as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        s = run_batch(folder, tmp_path / "out", scheduler=cluster.scheduler_address, quiet=True, task=fake_task)
    assert [r["status"] for r in s.rows] == ["ok", "ok"]
    assert json.loads((tmp_path / "out" / "b.json").read_text())["batch"]["substeps"] == DEFAULT_SUBSTEPS


@pytest.mark.dask
def test_dask_bad_address(folder, tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.setattr(batch, "DASK_CONNECT_TIMEOUT", "1s")
    with pytest.raises(BatchError, match="cannot connect to the Dask scheduler"):
        run_batch(folder, tmp_path / "out", scheduler="tcp://127.0.0.1:1", quiet=True, task=fake_task)
    assert not (tmp_path / "out").exists()


def test_run_job_wiring(tmp_path, ledge, monkeypatch):
    """The real run_job with detection stubbed: scenario and trace are read, the JSON has the result."""
    from featloc import detection
    from featloc.io.files import write_trace
    from featloc.simulation.simulate import simulate_trace

    trace, _ = simulate_trace(ledge, [0.02, 0.035], tf=0.05)
    write_trace(tmp_path / "t.csv", trace)
    seen = {}

    def fake_detect(sc, tr, substeps=2, **kw):
        seen["trace"] = tr
        loc = SimpleNamespace(to_dict=lambda: {"tau": np.array([0.02, 0.035]), "converged": True,
                                               "features": [{"index": 0}, {"index": 1}]})
        return SimpleNamespace(localization=loc, sequence=("flat", "slope", "flat"), tau0=np.array([0.02, 0.03]))

    monkeypatch.setattr(detection, "detect", fake_detect)
    job = Job("t", str(SCEN_DIR / "ledge_finger3r.toml"), str(tmp_path / "t.csv"))
    row, text = batch.run_job(job)
    assert row["status"] == "ok" and row["converged"] and row["features"] == 2
    doc = json.loads(text)
    assert doc["tau"] == [0.02, 0.035] and doc["detection"]["sequence"] == ["flat", "slope", "flat"]
    np.testing.assert_allclose(seen["trace"].q, trace.q, rtol=0, atol=1e-9)
    row, text = batch.run_job(Job("x", job.scenario, str(tmp_path / "missing.csv")))
    assert text is None and row["status"] == "error" and "missing.csv: file not found" in row["error"]


def test_cli(folder, tmp_path, capsys, monkeypatch):
    from featloc.cli.main import main

    monkeypatch.setattr(batch, "run_job", fake_task)
    out = tmp_path / "out"
    assert main(["batch", str(folder), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "2 traces: 2 run, 0 already done (skipped), 2 converged, 0 failed" in printed
    assert main(["batch", str(folder), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    assert "0 run, 2 already done" in capsys.readouterr().out
    (folder / "bad.csv").write_text("t,q1\n")
    assert main(["batch", str(folder), "--out", str(out), "--workers", "1", "--quiet"]) == 1
    assert "featloc batch: bad: TraceError: broken" in capsys.readouterr().err
    assert main(["batch", str(tmp_path / "nope"), "--out", str(tmp_path / "o2"), "--quiet"]) == 2
    assert not (tmp_path / "o2").exists()
