"""The default library, built once per test session by the demo's own step, and its runs.

Shared by tests/test_library_controller.py, tests/test_study.py and tests/test_demo.py:
the build (125 stance solves, about 8 s on 2 cores) is the expensive part.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
from functools import cache
from pathlib import Path

CRITERIA_HOPS = 6  # hops per run of the criteria test (the runs are longer)


@cache
def default_library() -> tuple[Path, dict]:
    """A freshly built default library (``jobs.demo``'s build step) and what the step said."""
    from jobs.demo import ensure_library

    root = Path(tempfile.mkdtemp(prefix="hopper-default-library-"))
    atexit.register(shutil.rmtree, root, True)
    path = root / "default.h5"
    return path, ensure_library(path, progress=False, workers=2)
