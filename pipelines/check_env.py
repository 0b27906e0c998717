"""`python -m tacocc_prep.check_env`: fail early, with the fix, when the prep environment is broken."""

from __future__ import annotations

import sys


def main() -> int:
    problems = []
    try:
        import numpy

        if int(numpy.__version__.split(".")[0]) >= 2:
            problems.append(f"numpy {numpy.__version__}: nuscenes-devkit needs numpy < 2")
    except ImportError:
        problems.append("numpy is missing")
    for mod, hint in [
        ("pyarrow", "pyarrow < 26 beside numpy 1.x"),
        ("nuscenes", "nuscenes-devkit"),
        ("torch", "torch"),
        ("numba", "numba: prep's lidar loops (pipelines/lidar/)"),
    ]:
        try:
            __import__(mod)
        except Exception as exc:  # pyarrow 26 raises at import with numpy 1.x
            problems.append(f"import {mod} failed ({hint}): {exc}")
    try:
        from .open3d_import import import_open3d

        import_open3d()
    except ImportError as exc:
        problems.append(str(exc))
    for p in problems:
        print(f"check_env: {p}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
