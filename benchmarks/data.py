"""Where the benchmarks find the real sequences (see shared/data/SOURCES.md): `data_dir()`,
the one rule every benchmark's default uses."""

from __future__ import annotations

import os
from pathlib import Path


def data_dir() -> Path:
    """$MESHWAVE_DATA, else `shared/data` in the checkout's parent folder (`../shared/data`
    beside the repository); it may be absent."""
    env = os.environ.get("MESHWAVE_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"
