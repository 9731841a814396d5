"""Bundled data: the URDFs (``urdf/`` in the source tree) and the example scenarios (``examples/scenarios/``),
shipped in the wheel as ``featloc/urdf`` and ``featloc/scenarios`` (pyproject's ``package-dir``).

Found with :mod:`importlib.resources` in an installed package; in a source checkout (an editable install, or
``PYTHONPATH``) the same files are read from their places in the tree.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

__all__ = ["bundled_path", "demo_scenario"]

# name in the package -> folder in the source tree, relative to the checkout root
_SOURCE_DIRS = {"urdf": Path("urdf"), "scenarios": Path("examples") / "scenarios"}


def bundled_path(kind: str, *parts: str) -> Path:
    """The bundled file ``parts`` of ``kind`` (``"urdf"`` or ``"scenarios"``), e.g.
    ``bundled_path("scenarios", "surfaces", "bump_omni.toml")``.  Raises FileNotFoundError naming where it looked."""
    if kind not in _SOURCE_DIRS:
        raise ValueError(f"unknown kind of bundled data {kind!r}; expected one of {sorted(_SOURCE_DIRS)}")
    installed = Path(str(importlib.resources.files("featloc"))) / kind
    checkout = Path(__file__).resolve().parent.parent / _SOURCE_DIRS[kind]
    for root in (installed, checkout):
        candidate = root.joinpath(*parts)
        if candidate.exists():
            return candidate
    raise FileNotFoundError(f"bundled {kind} file {'/'.join(parts)!r} not found in {installed} or {checkout}")


def demo_scenario() -> Path:
    """The scenario of ``featloc demo``: the paper's Section III finger on a flat-slope-flat ledge."""
    return bundled_path("scenarios", "ledge_finger3r.toml")
