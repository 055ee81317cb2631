"""`meshwave serve` refuses bad arguments and settings with one line and exit code 2, before
it binds: no traceback, no server started."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from service.cli import main
from service.settings import Settings, check_data_dir, describe_errors

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("MESHWAVE_"):
            monkeypatch.delenv(name)


def _serve(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    """Run `meshwave serve ARGS` in this process; (exit code, stderr)."""
    try:
        code = main(["serve", *args])
    except SystemExit as exc:  # argparse's usage errors
        code = int(exc.code or 0)
    return code, capsys.readouterr().err


def _last_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert lines, "nothing on stderr"
    assert "Traceback" not in err
    return lines[-1]


def test_port_out_of_range_in_a_real_process() -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MESHWAVE_")}
    proc = subprocess.run(
        [sys.executable, "-m", "service.cli", "serve", "--port", "99999"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == (
        "meshwave serve: error: argument --port: 99999 is out of range 1-65535"
    )


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--port", "-1"], "argument --port: -1 is out of range 1-65535"),
        (["--port", "http"], "argument --port: expected an integer, not 'http'"),
        (["--workers", "0"], "argument --workers: 0 is out of range 1-256"),
    ],
)
def test_bad_numbers_name_the_argument(
    capsys: pytest.CaptureFixture[str], args: list[str], expected: str
) -> None:
    code, err = _serve(capsys, *args)
    assert code == 2
    line = _last_line(err)
    assert line.endswith(expected), line
    assert "environment" not in line and "MESHWAVE_" not in line


def test_data_dir_that_cannot_be_created(capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _serve(capsys, "--data-dir", "/proc/nope")
    assert code == 2
    assert _last_line(err) == (
        "meshwave serve: error: --data-dir: cannot create the directory /proc/nope: "
        "No such file or directory"
    )


def test_data_dir_that_is_a_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    f = tmp_path / "plain-file"
    f.write_text("x")
    code, err = _serve(capsys, "--data-dir", str(f))
    assert code == 2
    assert _last_line(err).endswith(f"--data-dir: {f} exists and is not a directory")


def test_invalid_environment_names_the_variable(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("MESHWAVE_WORKERS", "0")
    monkeypatch.setenv("MESHWAVE_API_KEYS", "short")
    code, err = _serve(capsys, "--data-dir", str(tmp_path))
    assert code == 2
    line = _last_line(err)
    assert "MESHWAVE_WORKERS=0: Input should be greater than or equal to 1" in line
    assert "MESHWAVE_API_KEYS: every API key must be at least 8 characters long" in line
    assert "short" not in line  # a key, even a bad one, is not echoed


def test_busy_port(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        port = sock.getsockname()[1]
        code, err = _serve(capsys, "--port", str(port), "--data-dir", str(tmp_path))
    assert code == 2
    assert _last_line(err).endswith(f"cannot listen on 127.0.0.1:{port}: Address already in use")


def test_open_mode_refuses_a_public_address(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    code, err = _serve(capsys, "--host", "0.0.0.0", "--data-dir", str(tmp_path))
    assert code == 2
    assert "refusing to listen on '0.0.0.0' without API keys" in _last_line(err)


def test_check_data_dir_creates_nested_directories(tmp_path: Path) -> None:
    target = tmp_path / "a" / "b"
    check_data_dir(target)
    assert target.is_dir()
    assert list(target.iterdir()) == []  # the write probe leaves nothing behind


def test_describe_errors_one_line_per_setting() -> None:
    with pytest.raises(ValidationError) as info:
        Settings(workers=0, job_timeout_s=-1)  # type: ignore[arg-type]
    assert describe_errors(info.value) == [
        "MESHWAVE_WORKERS=0: Input should be greater than or equal to 1",
        "MESHWAVE_JOB_TIMEOUT_S=-1: Input should be greater than 0",
    ]


def test_port_from_the_environment_is_checked_too(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("MESHWAVE_PORT", "70000")
    code, err = _serve(capsys, "--data-dir", str(tmp_path))
    assert code == 2
    assert (
        _last_line(err)
        == "meshwave serve: error: MESHWAVE_PORT=70000: 70000 is out of range 1-65535"
    )
