"""``featloc native``: build the C++ kernels now and report their use.
"""

from __future__ import annotations

from featloc.backend.native import status


def cmd_native(args) -> int:
    info = status()
    for key in ("setting", "available", "library", "threads", "reason"):
        if key in info:
            print(f"{key}: {info[key]}")
    return 0 if info["available"] else 1


def register_cli(sub) -> None:
    """``featloc native``: build the native kernels now (they are otherwise built at first use) and report."""
    p = sub.add_parser("native", help="build the native C++ kernels if needed and report whether they are used")
    p.set_defaults(func=cmd_native)
