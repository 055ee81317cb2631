"""The `meshwave` console script (service.cli) end to end: serve, upload, fetch, codec commands."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.test_client_support import (
    API_KEY,
    REPO,
    Server,
    frame_paths,
    require_stack,
    run_server,
    write_obj_frames,
)


def meshwave(
    *args: str, env: dict[str, str] | None = None, timeout: float = 60
) -> subprocess.CompletedProcess[str]:
    """Run `python -m service.cli ARGS` (what the console script calls)."""
    full = {k: v for k, v in os.environ.items() if not k.startswith("MESHWAVE_")}
    full["PYTHONPATH"] = str(REPO) + os.pathsep + full.get("PYTHONPATH", "")
    full.update(env or {})
    return subprocess.run(
        [sys.executable, "-m", "service.cli", *args],
        cwd=REPO,
        env=full,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@dataclass
class Ran:
    returncode: int
    stdout: str
    stderr: str


Cli = Callable[..., Ran]


@pytest.fixture
def cli(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> Cli:
    """`service.cli.main(ARGS)` in this process (quicker than a subprocess), output captured."""
    from service.cli import main

    def run(*args: str, env: dict[str, str] | None = None) -> Ran:
        with monkeypatch.context() as m:
            for k in [k for k in os.environ if k.startswith("MESHWAVE_")]:
                m.delenv(k)
            for k, v in (env or {}).items():
                m.setenv(k, v)
            capsys.readouterr()
            rc = main(list(args))
            out, err = capsys.readouterr()
        return Ran(rc, out, err)

    return run


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    require_stack()
    with run_server(tmp_path_factory.mktemp("data")) as srv:
        yield srv


@pytest.fixture(scope="module")
def uploaded(server: Server, tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    folder = tmp_path_factory.mktemp("frames")
    write_obj_frames(folder, frames=13)
    res = meshwave(
        "upload", str(folder), "--server", server.url, "--kg", "0.5", "--levels", "2",
        "--wait", "--json", env={"MESHWAVE_API_KEY": API_KEY},
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    out: dict[str, object] = json.loads(res.stdout)
    return out


def test_codec_commands_still_there() -> None:
    res = meshwave("--help")
    assert res.returncode == 0
    for cmd in ("encode", "decode", "info", "demo", "serve", "upload", "fetch"):
        assert cmd in res.stdout


def test_upload_wait_json(uploaded: dict[str, object], server: Server) -> None:
    st = uploaded["status"]
    assert isinstance(st, dict) and st["status"] == "done" and st["frames"] == 13
    assert uploaded["url"] == f"{server.url}/v1/animations/{uploaded['id']}"
    assert uploaded["read_token"]


def test_upload_needs_key(server: Server, tmp_path: Path, cli: Cli) -> None:
    write_obj_frames(tmp_path, frames=3)
    res = cli("upload", *map(str, frame_paths(tmp_path)), "--server", server.url, "-q")
    assert res.returncode == 2
    assert "HTTP 401" in res.stderr and "Traceback" not in res.stderr


def test_fetch_progressive_with_token(
    uploaded: dict[str, object], server: Server, tmp_path: Path, cli: Cli
) -> None:
    from codec.io import read_animation

    out = tmp_path / "out.npz"
    res = cli(
        "fetch", str(uploaded["url"]), str(out), "--progressive",
        "--token", str(uploaded["read_token"]), "--json",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    rep = json.loads(res.stdout)
    # format 1.2: layer by layer, each with its recorded KG, every layer every frame
    layers = rep["layers"]
    assert [x["layer"] for x in layers] == list(range(len(layers))) and len(layers) >= 2
    assert {x["frames"] for x in layers} == {13}
    kgs = [x["kg"] for x in layers]
    assert kgs == sorted(kgs, reverse=True) and kgs[-1] <= 0.5 + 1e-6  # uploaded with --kg 0.5
    assert [x["prefix_bytes"] for x in layers] == sorted(x["prefix_bytes"] for x in layers)
    assert 0 < rep["time_to_first_frame_ms"] < 10_000
    assert read_animation(out).frames == 13


def test_fetch_whole_stream_token_in_url_and_text_report(
    uploaded: dict[str, object], tmp_path: Path, cli: Cli
) -> None:
    from codec.io import read_animation

    out = tmp_path / "frames_out"
    url = f"{uploaded['url']}?token={uploaded['read_token']}"
    res = cli("fetch", url, str(out), "-q")
    assert res.returncode == 0, res.stderr
    assert "13 frames" in res.stdout
    assert read_animation(out).frames == 13
    res = cli("fetch", url.split("?")[0], str(tmp_path / "x.npz"), "--progressive")
    assert res.returncode == 2 and "HTTP 40" in res.stderr  # private: no token, no key
    res = cli("fetch", str(uploaded["url"]), str(tmp_path / "y.npz"), "--progressive",
                   env={"MESHWAVE_API_KEY": API_KEY})  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "time to first decoded frame" in res.stdout
    assert "segment 0 layer 0 (" in res.stderr and ", KG " in res.stderr
    res = cli("fetch", url, str(tmp_path / "lf.npz"), "--progressive", "--layers", "1", "-q")
    assert res.returncode == 0, res.stderr
    assert read_animation(tmp_path / "lf.npz").frames == 13  # one layer: every frame
    res = cli("fetch", url, str(tmp_path / "lf.npz"), "--progressive", "--levels", "0", "-q")
    assert res.returncode == 2 and "choose layers, not levels" in res.stderr


def test_fetch_bad_url_is_a_clean_error(tmp_path: Path, cli: Cli) -> None:
    res = cli("fetch", "not-a-url", str(tmp_path / "o.npz"))
    assert res.returncode == 2 and "expected an animation URL" in res.stderr
