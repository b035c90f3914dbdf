import os
import sys
from pathlib import Path

import pytest

# `batnet.labels`, `batnet.metrics` and `batnet.data` are torch-free and used by these tests.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def chiro_binary():
    """The built `chiro` binary: `CHIRO_BIN`, else `target/debug/chiro` or `target/release/chiro`
    of this checkout; `None` when there is none (tests then skip and say why)."""
    candidates = [os.environ.get("CHIRO_BIN")] if os.environ.get("CHIRO_BIN") else []
    candidates += [str(REPO / "target" / "debug" / "chiro"), str(REPO / "target" / "release" / "chiro")]
    for c in candidates:
        if c and Path(c).is_file() and os.access(c, os.X_OK):
            return c
    return None
