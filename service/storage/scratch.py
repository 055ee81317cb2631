"""Scratch space: local temporary files of one process (uploads being received, decodes being
written, a job's inputs and output), under `Settings.scratch_path`.

Several processes may share the scratch root (an API server and `meshwave worker`s on one
machine), so each gets its own directory `p<pid>-<random>` and removes it when it stops;
the directories of processes that died (their pid is gone) are removed by the next one.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def open_scratch(root: Path) -> Path:
    """A new scratch directory of this process under `root` (created); stale ones of dead
    processes are removed first."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    for entry in root.iterdir():
        name = entry.name
        if entry.is_dir() and name.startswith("p") and "-" in name:
            pid = name[1:].split("-", 1)[0]
            if pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)):
                shutil.rmtree(entry, ignore_errors=True)
    return Path(tempfile.mkdtemp(prefix=f"p{os.getpid()}-", dir=root))


def close_scratch(path: Path) -> None:
    """Remove a directory made by `open_scratch` and everything in it."""
    shutil.rmtree(path, ignore_errors=True)
