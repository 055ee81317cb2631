"""The real sequences are found by one rule, the same for tests and benchmarks."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks.data import data_dir
from tests.conftest import real_data_dir

CHECKOUT = Path(__file__).resolve().parents[1]


def test_default_is_shared_data_beside_the_checkout(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MESHWAVE_DATA", raising=False)
    assert real_data_dir() == CHECKOUT.parent / "shared" / "data"
    assert data_dir() == real_data_dir()


def test_environment_overrides_it(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("MESHWAVE_DATA", str(tmp_path))
    assert real_data_dir() == tmp_path
    assert data_dir() == tmp_path

