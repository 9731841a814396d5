"""The flat module names of featloc <= 0.1 (``featloc.localization``, ``featloc.measurement``, ...) as aliases of
their new homes in the subpackages, so that code written against them keeps working.

An alias is a read-only view: ``featloc.measurement.read_trace`` is ``featloc.io.files.read_trace``, but
setting an attribute on the alias (e.g. a monkeypatch) does not reach the new module.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import types

__all__ = ["MOVED", "install"]

# old module -> the modules that now hold its names (searched in order)
MOVED: dict[str, tuple[str, ...]] = {
    "featloc.robot": ("featloc.model.robot",),
    "featloc.scenario": ("featloc.model.scenario", "featloc.io.scenario_toml"),
    "featloc.dynamics": ("featloc.model.dynamics",),
    "featloc.hybrid": ("featloc.model.hybrid", "featloc.model.grid"),
    "featloc.rolling": ("featloc.model.rolling",),
    "featloc.measurement": ("featloc.io.trace", "featloc.io.files", "featloc.estimation.reference",
                            "featloc.simulation.noise"),
    "featloc.rosbag": ("featloc.io.rosbag",),
    "featloc.loss": ("featloc.estimation.loss",),
    "featloc.adjoints": ("featloc.estimation.adjoints",),
    "featloc.uncertainty": ("featloc.estimation.uncertainty",),
    "featloc.localization": ("featloc.estimation.localization", "featloc.estimation.results",
                             "featloc.estimation.problem", "featloc.estimation.solver",
                             "featloc.estimation.statistics", "featloc.model.surface", "featloc.model.grid"),
    "featloc.relaxation": ("featloc.detection.relaxation",),
    "featloc.mujoco_validation": ("featloc.simulation.mujoco",),
    "featloc.visualization": ("featloc.viz.figures",),
    "featloc.view3d": ("featloc.viz.view3d",),
    "featloc.report": ("featloc.viz.report",),
}


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, fullname, path=None, target=None):
        return importlib.util.spec_from_loader(fullname, self) if fullname in MOVED else None

    def create_module(self, spec):
        module = types.ModuleType(spec.name, f"Moved: see {', '.join(MOVED[spec.name])}.")
        targets = [importlib.import_module(m) for m in MOVED[spec.name]]

        def __getattr__(name: str):  # noqa: N807 - the module attribute hook of PEP 562
            for t in targets:
                if hasattr(t, name):
                    return getattr(t, name)
            raise AttributeError(f"module {spec.name!r} (moved to {', '.join(MOVED[spec.name])}) has no "
                                 f"attribute {name!r}")

        module.__getattr__ = __getattr__  # PEP 562
        return module

    def exec_module(self, module) -> None:
        pass


def install() -> None:
    """Make the old module names importable (once per interpreter)."""
    if not any(isinstance(f, _Alias) for f in sys.meta_path):
        sys.meta_path.append(_Alias())
