"""``featloc batch``: detection and localization over many traces, resumable, on a process pool or Dask.

::

    featloc batch DIR_OR_MANIFEST --out DIR [--workers N] [--scheduler ADDRESS] [--substeps 1] [--topic T] [--quiet]

The input is a folder (every ``DIR/*.csv`` but the scenario's desired trajectory, every ROS 1 ``DIR/*.bag`` and
ROS 2 bag folder ``DIR/<name>/metadata.yaml``, with ``DIR/scenario.toml``) or a manifest of (scenario, trace)
pairs in TOML, JSON or CSV (see docs/batch.md).  ``--topic`` is the ``JointState`` topic of every bag trace that
does not name its own (a manifest entry's ``topic``).  Each trace runs
:func:`featloc.detection.detect` (relaxation -> hypothesis -> localization) and its result is written
atomically to ``OUT/<name>.json``; a result that already exists is skipped, so an interrupted batch resumes
where it stopped.  Traces run on a local process
pool (``--workers``, default: the number of CPUs) or, with ``--scheduler tcp://host:port``, on a Dask
distributed cluster (workers need the same paths; results are written by the client).  A progress bar runs
on stderr; at the end a summary table (converged, tau, features per trace) is printed and written to
``OUT/summary.json`` and ``OUT/summary.csv``.

Exit status: 0 when every trace converged, 1 when some did not converge or failed, 2 on a bad manifest.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from featloc.estimation.problem import DEFAULT_SUBSTEPS
from featloc.io.atomic import atomic_write_text, to_json
from featloc.io.rosbag import is_bag
from featloc.util import ONE_BLAS_THREAD

__all__ = ["BatchError", "Job", "discover", "run_job", "run_batch", "BatchSummary", "summary_table"]

SCENARIO_IN_DIR = "scenario.toml"
_SUMMARY_FILES = ("summary.json", "summary.csv")
_ENTRY_KEYS = ("scenario", "trace", "name", "topic")
DASK_CONNECT_TIMEOUT = "10s"  # how long to wait for the scheduler at --scheduler
# Math-library threads of the pool's worker processes.  featloc's linear algebra is on small matrices (KKT
# systems of a few joints, recursions over a few hundred steps), where OpenBLAS's own threads only compete with
# the other workers for the cores: on the 2-core machine one short-trace detection took 10.4 s with OpenBLAS's
# default threads and 3.7 s with one (docs/batch.md).  Dask's workers set the same variables
# (distributed's nanny "pre-spawn-environ").  The native kernels' linearization threads likewise: the workers
# already fill the cores.  Values the user has set are kept.
WORKER_ENV = {**ONE_BLAS_THREAD, "FEATLOC_THREADS": "1"}


class BatchError(ValueError):
    """A bad batch input (folder, manifest); the message names the file and the entry."""


@dataclass(frozen=True)
class Job:
    """One trace of a batch: ``name`` is the stem of its result file ``OUT/<name>.json``."""

    name: str
    scenario: str
    trace: str
    topic: str | None = None
    smoothing: float | str | None = None  # [measurement] smoothing_sigma override ("auto" or samples)


# --------------------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------------------


def _check_name(name: str, where: str) -> str:
    if not name or name != name.strip() or any(c in name for c in "/\\\r\n") or name.startswith("."):
        raise BatchError(f"{where}: name {name!r} cannot be a result file name (no slashes, line breaks, "
                         "surrounding spaces or leading dot)")
    if name + ".json" in _SUMMARY_FILES:
        raise BatchError(f"{where}: name {name!r} is reserved for the batch summary")
    return name


def _scenario_inputs(scenario: Path) -> set[Path]:
    """Files the scenario itself reads (its desired trajectory CSV): not traces of the batch."""
    try:
        doc = tomllib.loads(scenario.read_text(encoding="utf-8"))
        desired = doc.get("controller", {}).get("desired")
    except (OSError, ValueError, AttributeError):
        return set()  # the scenario's own errors are reported when it is loaded
    return {(scenario.parent / desired).resolve()} if isinstance(desired, str) else set()


def _from_dir(folder: Path) -> list[Job]:
    scenario = folder / SCENARIO_IN_DIR
    if not scenario.is_file():
        raise BatchError(f"{folder}: a batch folder needs {SCENARIO_IN_DIR} next to the traces (*.csv, *.bag, "
                         f"ROS 2 bag folders); {scenario} not found")
    exclude = _scenario_inputs(scenario)
    traces = [p for p in folder.glob("*.csv") if p.is_file() and p.resolve() not in exclude]
    traces += [p for p in folder.glob("*.bag") if p.is_file()]
    traces += [p for p in folder.iterdir() if p.is_dir() and (p / "metadata.yaml").is_file()]  # ROS 2 bags
    if not traces:
        raise BatchError(f"{folder}: no traces (*.csv, *.bag or ROS 2 bag folders) in the folder")
    jobs: list[Job] = []
    seen: dict[str, Path] = {}
    for p in sorted(traces):
        name = _check_name(p.name if p.is_dir() else p.stem, str(p))
        if name in seen:  # run.csv and run.bag would write the same OUT/run.json
            raise BatchError(f"{folder}: traces {seen[name].name} and {p.name} have the same result name "
                             f"{name!r}; rename one, or list them in a manifest with distinct names")
        seen[name] = p
        jobs.append(Job(name, str(scenario.absolute()), str(p.absolute())))
    return jobs


def _entries_from_manifest(path: Path) -> tuple[list[tuple[str, dict]], dict]:
    """``([(label, entry)], defaults)`` from a TOML, JSON or CSV manifest."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise BatchError(f"{path}: cannot read manifest: {exc.strerror or exc}") from None
    suffix = path.suffix.lower()
    if suffix == ".toml":
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise BatchError(f"{path}: TOML syntax error: {exc}") from None
        runs = doc.get("run", None)
        unknown = sorted(set(doc) - {"run", "scenario"})
        if unknown:
            raise BatchError(f"{path}: unknown key {unknown[0]!r}; a TOML manifest has [[run]] tables "
                             "(scenario, trace, name, topic) and an optional top-level scenario")
        if not isinstance(runs, list):
            raise BatchError(f"{path}: expected [[run]] tables with scenario and trace, got "
                             f"{'nothing' if runs is None else type(runs).__name__}")
        defaults = {"scenario": doc["scenario"]} if "scenario" in doc else {}
        return [(f"[[run]] {i + 1}", e) for i, e in enumerate(runs)], defaults
    if suffix == ".json":
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise BatchError(f"{path}: not a JSON file: {exc}") from None
        defaults = {}
        if isinstance(doc, dict):
            unknown = sorted(set(doc) - {"runs", "scenario"})
            if unknown or "runs" not in doc:
                raise BatchError(f"{path}: a JSON manifest is a list of {{scenario, trace}} objects or "
                                 f"{{\"runs\": [...], \"scenario\": ...}}; got keys {sorted(doc)}")
            defaults = {"scenario": doc["scenario"]} if "scenario" in doc else {}
            doc = doc["runs"]
        if not isinstance(doc, list):
            raise BatchError(f"{path}: expected a list of runs, got {type(doc).__name__}")
        return [(f"entry {i + 1}", e) for i, e in enumerate(doc)], defaults
    if suffix == ".csv":
        rows = list(csv.reader(io.StringIO(text)))
        rows = [(i + 1, r) for i, r in enumerate(rows) if r and not r[0].lstrip().startswith("#")]
        if not rows:
            raise BatchError(f"{path}: empty manifest")
        head_no, header = rows[0]
        header = [h.strip() for h in header]
        for h in header:
            if h not in _ENTRY_KEYS:
                raise BatchError(f"{path}: line {head_no}: unknown column {h!r}; expected scenario, trace "
                                 "(and optionally name, topic)")
        out = []
        for no, r in rows[1:]:
            if len(r) != len(header):
                raise BatchError(f"{path}: line {no}: expected {len(header)} values ({', '.join(header)}), "
                                 f"got {len(r)}")
            out.append((f"line {no}", {h: v.strip() for h, v in zip(header, r, strict=True) if v.strip()}))
        return out, {}
    raise BatchError(f"{path}: unknown manifest format {path.suffix!r}; expected a folder or a .toml, .json or "
                     ".csv manifest")


def discover(source: str | os.PathLike, *, topic: str | None = None) -> list[Job]:
    """The jobs of a batch folder or manifest (paths in a manifest are relative to its folder).

    ``topic`` (``--topic``) becomes the topic of every ROS bag trace that has none of its own (a manifest
    entry's ``topic`` wins); CSV/NPZ traces never get it.  A topic when no trace is a bag is an error.
    """
    source = Path(source)
    if not source.exists():
        raise BatchError(f"{source}: not found (expected a folder of traces or a manifest)")
    if topic is not None and (not isinstance(topic, str) or not topic):
        raise BatchError(f"--topic: expected a non-empty topic name, got {topic!r}")
    jobs = _from_dir(source) if source.is_dir() else _from_manifest(source)
    if topic is None:
        return jobs
    bags = [is_bag(j.trace) for j in jobs]
    if not any(bags):
        raise BatchError(f"{source}: --topic {topic} given but none of its {len(jobs)} trace(s) is a ROS bag "
                         "(a .bag file or a ROS 2 bag folder with metadata.yaml)")
    return [Job(j.name, j.scenario, j.trace, topic) if bag and j.topic is None else j
            for j, bag in zip(jobs, bags, strict=True)]


def _from_manifest(source: Path) -> list[Job]:
    entries, defaults = _entries_from_manifest(source)
    if not entries:
        raise BatchError(f"{source}: the manifest lists no runs")
    base = source.parent
    jobs: list[Job] = []
    for label, entry in entries:
        where = f"{source}: {label}"
        if not isinstance(entry, dict):
            raise BatchError(f"{where}: expected a table/object with scenario and trace, got {entry!r}")
        unknown = sorted(set(entry) - set(_ENTRY_KEYS))
        if unknown:
            raise BatchError(f"{where}: unknown key {unknown[0]!r}; allowed: {', '.join(_ENTRY_KEYS)}")
        e = {**defaults, **entry}
        for key in ("scenario", "trace"):
            if key not in e:
                raise BatchError(f"{where}: missing {key}")
        for key, v in e.items():
            if not isinstance(v, str) or not v:
                raise BatchError(f"{where}: {key}: expected a non-empty string, got {v!r}")
        trace = base / e["trace"]
        name = _check_name(e.get("name", Path(e["trace"]).stem), where)
        jobs.append(Job(name, str((base / e["scenario"]).absolute()), str(trace.absolute()), e.get("topic")))
    seen: dict[str, int] = {}
    for i, job in enumerate(jobs):
        if job.name in seen:
            raise BatchError(f"{source}: {entries[i][0]}: result name {job.name!r} is used twice (also by "
                             f"{entries[seen[job.name]][0]}); give each run a unique name")
        seen[job.name] = i
    return jobs


# --------------------------------------------------------------------------------------------------------
# One trace
# --------------------------------------------------------------------------------------------------------


def _row(job: Job, doc: dict | None, status: str, error: str | None = None, elapsed: float = 0.0) -> dict:
    row = {"name": job.name, "status": status, "converged": None, "tau": [], "features": None,
           "elapsed_s": elapsed, "scenario": job.scenario, "trace": job.trace, "error": error}
    if doc is not None:
        row["converged"] = bool(doc.get("converged"))
        row["tau"] = [float(v) for v in doc.get("tau", [])]
        row["features"] = len(doc.get("features", []))
        row["elapsed_s"] = float(doc.get("batch", {}).get("elapsed_s", elapsed))
    return row


def run_job(job: Job | dict, substeps: int = DEFAULT_SUBSTEPS) -> tuple[dict, str | None]:
    """Detect and localize one trace; returns ``(summary row, result JSON text or None on error)``.

    Input errors (bad scenario, trace) and diverging simulations are caught into the row (status
    ``"error"``); this runs in the worker processes.
    """
    import warnings

    from featloc.detection import detect
    from featloc.io.files import read_trace
    from featloc.io.scenario_toml import load_scenario

    job = Job(**job) if isinstance(job, dict) else job
    start = time.perf_counter()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            sc = load_scenario(job.scenario).with_smoothing(job.smoothing)
            trace = read_trace(job.trace, sc.robot, topic=job.topic)
            det = detect(sc, trace, substeps=substeps)
        loc = det.localization
        doc = loc.to_dict()
        doc["detection"] = {"sequence": list(det.sequence), "tau0": [float(v) for v in det.tau0],
                            "sequence_given": bool(getattr(det, "sequence_given", False))}
        doc["batch"] = {"name": job.name, "scenario": job.scenario, "trace": job.trace, "topic": job.topic,
                        "elapsed_s": time.perf_counter() - start,
                        "warnings": [str(w.message) for w in caught]}
        return _row(job, doc, "ok"), to_json(doc)
    except (ValueError, FileNotFoundError, FloatingPointError) as exc:  # LinAlgError is a ValueError
        return _row(job, None, "error", f"{type(exc).__name__}: {exc}", time.perf_counter() - start), None


# --------------------------------------------------------------------------------------------------------
# The batch
# --------------------------------------------------------------------------------------------------------


@dataclass
class BatchSummary:
    rows: list[dict]  # one per job, in job order
    out: Path
    skipped: int
    ran: int
    elapsed_s: float

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.rows if r["status"] == "error"]

    @property
    def all_converged(self) -> bool:
        return all(r["status"] != "error" and r["converged"] for r in self.rows)


def _finished(path: Path) -> dict | None:
    """The result document at ``path`` when it is a complete featloc result (else ``None``: run again)."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and "tau" in doc and "converged" in doc else None


@contextmanager
def _worker_environ() -> Iterator[None]:
    """:data:`WORKER_ENV` in ``os.environ`` (where not set already) while worker processes are started."""
    added = {k: v for k, v in WORKER_ENV.items() if k not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


def _pool_results(jobs: list[Job], workers: int | None, substeps: int, task) -> Iterable[tuple[dict, str | None]]:
    if workers == 1 or len(jobs) <= 1:
        for job in jobs:
            yield task(job, substeps)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # "spawn", not fork: a forked worker inherits this process's already started OpenBLAS with its thread
    # count, a spawned one reads WORKER_ENV when it imports numpy.  A spawn pool starts its processes on
    # demand inside submit(), hence the environment around the submits.
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        with _worker_environ():
            futures = [pool.submit(task, job, substeps) for job in jobs]
        try:
            for fut in as_completed(futures):
                yield fut.result()
        finally:
            for fut in futures:
                fut.cancel()


def _dask_results(jobs: list[Job], scheduler: str, substeps: int, task) -> Iterable[tuple[dict, str | None]]:
    try:
        from distributed import Client, as_completed
    except ImportError as exc:
        raise BatchError(f"--scheduler needs Dask distributed ({exc}); install it with "
                         "pip install 'featloc[dask]'") from None
    try:
        client = Client(scheduler, timeout=DASK_CONNECT_TIMEOUT)
    except (OSError, TimeoutError, ValueError) as exc:
        raise BatchError(f"--scheduler {scheduler}: cannot connect to the Dask scheduler ({exc})") from None
    try:
        futures = [client.submit(task, asdict(job), substeps, pure=False) for job in jobs]
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        client.close()


def run_batch(source, out, *, workers: int | None = None, scheduler: str | None = None,
              substeps: int = DEFAULT_SUBSTEPS, quiet: bool = False, task: Callable | None = None,
              topic: str | None = None, smoothing: float | str | None = None) -> BatchSummary:
    """Run every job of ``source`` (folder or manifest) not yet finished in ``out``; see the module doc.

    ``topic``: the ``JointState`` topic of the bag traces that do not give their own (see :func:`discover`).
    ``smoothing``: ``[measurement] smoothing_sigma`` for every job (``"auto"`` or samples; None: the scenario's).
    ``task(job, substeps) -> (row, json_text)`` defaults to :func:`run_job` (tests substitute a cheap one;
    it must be importable by the workers).
    """
    from featloc.viz.report import progress

    start = time.perf_counter()
    jobs = discover(source, topic=topic)
    if smoothing is not None:
        jobs = [dataclasses.replace(j, smoothing=smoothing) for j in jobs]
    if workers is not None and workers < 1:
        raise BatchError(f"--workers must be >= 1, got {workers}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise BatchError(f"{out}: --out must be a folder")
    task = task or run_job
    rows: dict[str, dict] = {}
    pending: list[Job] = []
    for job in jobs:
        doc = _finished(out / f"{job.name}.json")
        if doc is not None:
            rows[job.name] = {**_row(job, doc, "ok"), "status": "skipped"}
        else:
            pending.append(job)
    if pending:  # the folder is created by the first write (a scheduler that cannot be reached leaves none)
        results = (_dask_results(pending, scheduler, substeps, task) if scheduler
                   else _pool_results(pending, workers, substeps, task))
        with progress(total=len(pending), desc="featloc batch", quiet=quiet, unit="trace") as bar:
            for row, text in results:
                if text is not None:
                    atomic_write_text(out / f"{row['name']}.json", text)
                rows[row["name"]] = row
                bar.update(1)
    ordered = [rows[j.name] for j in jobs]
    summary = BatchSummary(ordered, out, len(jobs) - len(pending), len(pending), time.perf_counter() - start)
    _write_summary(summary)
    return summary


def _write_summary(summary: BatchSummary) -> None:
    summary.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(summary.out / "summary.json", json.dumps({"runs": summary.rows}, indent=2))
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["name", "status", "converged", "tau", "features", "elapsed_s", "scenario", "trace", "error"])
    for r in summary.rows:
        w.writerow([r["name"], r["status"], "" if r["converged"] is None else r["converged"],
                    " ".join(f"{v:.6g}" for v in r["tau"]), "" if r["features"] is None else r["features"],
                    f"{r['elapsed_s']:.3f}", r["scenario"], r["trace"], r["error"] or ""])
    atomic_write_text(summary.out / "summary.csv", buf.getvalue())


def summary_table(rows: list[dict]) -> str:
    """A fixed-width table: trace, status, converged, tau, features."""
    width = max([5, *(len(r["name"]) for r in rows)])
    lines = [f"{'trace':<{width}} {'status':>8} {'converged':>9} {'features':>8}  tau [s]"]
    for r in rows:
        conv = "-" if r["converged"] is None else ("yes" if r["converged"] else "NO")
        feats = "-" if r["features"] is None else str(r["features"])
        tau = ", ".join(f"{v:.4f}" for v in r["tau"]) if r["tau"] else (r["error"] or "")
        lines.append(f"{r['name']:<{width}} {r['status']:>8} {conv:>9} {feats:>8}  {tau}")
    return "\n".join(lines)
