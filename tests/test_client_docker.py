"""docker/Dockerfile and docker/compose.yaml, checked without a Docker engine.

Here the runtime stage's ENTRYPOINT + CMD and ENV are parsed and the same command line is run
with the same environment outside Docker (the `meshwave` console script replaced by
`python -m service.cli`, which is what its entry point `service.cli:main` runs; the in-container
port, data dir and 0.0.0.0 bind replaced by a free loopback port, a temp dir and 127.0.0.1),
then /healthz is hit with the HEALTHCHECK command. CI also builds and runs the image for real
(docker/smoke.sh, from .ci/run).
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.test_client_support import REPO, free_port, require_stack, stop, wait_healthy

DOCKERFILE = REPO / "docker" / "Dockerfile"
COMPOSE = REPO / "docker" / "compose.yaml"
ENTRYPOINT_SCRIPT = REPO / "docker" / "entrypoint.sh"
# container-only paths of the image's ENV, not applied outside it
CONTAINER_ONLY_ENV = ("PATH", "NUMBA_CACHE_DIR")


@dataclass
class Stage:
    base: str
    name: str | None
    env: dict[str, str] = field(default_factory=dict)
    instructions: list[tuple[str, str]] = field(default_factory=list)


def _logical_lines(text: str) -> list[str]:
    out: list[str] = []
    cur = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not cur and (not line or line.startswith("#")):
            continue
        if line.startswith("#"):  # comment inside a continued instruction
            continue
        if line.endswith("\\"):
            cur += line[:-1] + " "
            continue
        out.append(cur + line)
        cur = ""
    if cur:
        out.append(cur)
    return out


def _parse_env(arg: str) -> dict[str, str]:
    parts = shlex.split(arg)
    if parts and "=" not in parts[0]:  # legacy `ENV KEY value`
        return {parts[0]: " ".join(parts[1:])}
    return dict(p.split("=", 1) for p in parts)


def parse_dockerfile(path: Path) -> list[Stage]:
    stages: list[Stage] = []
    args: dict[str, str] = {}
    for line in _logical_lines(path.read_text()):
        instr, _, rest = line.partition(" ")
        instr = instr.upper()
        rest = rest.strip()
        if instr == "ARG" and not stages:
            k, _, v = rest.partition("=")
            args[k] = v
        elif instr == "FROM":
            m = re.match(r"(\S+)(?:\s+AS\s+(\S+))?", rest, re.IGNORECASE)
            assert m, line
            base = re.sub(r"\$\{(\w+)\}", lambda g: args.get(g.group(1), ""), m.group(1))
            stages.append(Stage(base, m.group(2)))
        else:
            assert stages, f"{instr} before FROM"
            if instr == "ENV":
                stages[-1].env.update(_parse_env(rest))
            stages[-1].instructions.append((instr, rest))
    return stages


def last(stage: Stage, instr: str) -> str | None:
    found = [rest for i, rest in stage.instructions if i == instr]
    return found[-1] if found else None


def exec_form(value: str | None) -> list[str]:
    assert value and value.startswith("["), f"use the exec (JSON) form, got {value!r}"
    out = json.loads(value)
    assert isinstance(out, list) and all(isinstance(x, str) for x in out)
    return out


def container_argv(stage: Stage) -> list[str]:
    """The meshwave command line the image runs: ENTRYPOINT + CMD, through docker/entrypoint.sh
    (installed as `meshwave-entrypoint`, it ends by exec-ing `meshwave "$@"`)."""
    entry = exec_form(last(stage, "ENTRYPOINT"))
    cmd = exec_form(last(stage, "CMD"))
    if entry == ["meshwave-entrypoint"]:
        lines = [ln.strip() for ln in ENTRYPOINT_SCRIPT.read_text().splitlines() if ln.strip()]
        assert lines[-1] == 'exec meshwave "$@"', lines[-1]
        entry = ["meshwave"]
    return entry + cmd


@pytest.fixture(scope="module")
def runtime() -> Stage:
    stages = parse_dockerfile(DOCKERFILE)
    assert len(stages) >= 2, "multi-stage build expected"
    return stages[-1]


def test_dockerfile_shape(runtime: Stage) -> None:
    stages = parse_dockerfile(DOCKERFILE)
    assert "slim" in runtime.base
    installs = [rest for i, rest in stages[0].instructions if i == "RUN" and "pip install" in rest]
    assert any("-c constraints.txt" in rest for rest in installs), "pinned dependencies expected"
    user = last(runtime, "USER")
    assert user and user.split(":")[0] not in ("root", "0")
    assert "/data" in (last(runtime, "VOLUME") or "")
    assert runtime.env.get("MESHWAVE_DATA_DIR") == "/data"
    hc = last(runtime, "HEALTHCHECK")
    assert hc and "/healthz" in hc
    cmd = container_argv(runtime)
    assert cmd[:2] == ["meshwave", "serve"]
    assert cmd[cmd.index("--host") + 1] == "0.0.0.0"
    assert "MESHWAVE_API_KEYS" not in runtime.env, "no key may be baked into the image"
    # the console script the image calls is the one pyproject installs
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["meshwave"] == "service.cli:main"


def test_compose_requires_keys_and_uses_named_volume() -> None:
    yaml = pytest.importorskip("yaml")
    doc = yaml.safe_load(COMPOSE.read_text())
    api = doc["services"]["api"]
    assert api["build"]["dockerfile"] == "docker/Dockerfile"
    assert str(api["environment"]["MESHWAVE_API_KEYS"]).startswith("${MESHWAVE_API_KEYS:?")
    vol, _, target = api["volumes"][0].partition(":")
    assert target == "/data" and vol in doc["volumes"]
    assert any(str(p).endswith(":8000") for p in api["ports"])


def _localize(argv: list[str], port: int, data_dir: Path) -> list[str]:
    """The container command made runnable here: same flags, loopback port, temp data dir."""
    out = list(argv)
    if out[0] == "meshwave":
        out[:1] = [sys.executable, "-m", "service.cli"]
    for flag, value in (("--port", str(port)), ("--data-dir", str(data_dir))):
        if flag in out:
            out[out.index(flag) + 1] = value
    out[out.index("--host") + 1] = "127.0.0.1"
    return out


def _env(runtime: Stage, data_dir: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MESHWAVE_")}
    env.update({k: v for k, v in runtime.env.items() if k not in CONTAINER_ONLY_ENV})
    env["MESHWAVE_DATA_DIR"] = str(data_dir)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env.update(extra)
    return env


def test_container_command_starts_the_server(runtime: Stage, tmp_path: Path) -> None:
    require_stack()
    port = free_port()
    cmd = _localize(container_argv(runtime), port, tmp_path)
    # compose passes MESHWAVE_API_KEYS; with it the bind is allowed
    env = _env(runtime, tmp_path, MESHWAVE_API_KEYS="docker-test-key-123", MESHWAVE_PORT=str(port))
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)  # fmt: skip
    try:
        wait_healthy(f"http://127.0.0.1:{port}/healthz", proc)
        hc = last(runtime, "HEALTHCHECK") or ""
        check = exec_form(hc[hc.index("CMD") + 3 :].strip())
        assert check[0] == "python"
        check = [sys.executable, *check[1:]]
        # the HEALTHCHECK probes the configured port (MESHWAVE_PORT), not a fixed one
        assert subprocess.run(check, env=env, timeout=20).returncode == 0
        dead = {**env, "MESHWAVE_PORT": str(free_port())}
        assert subprocess.run(check, env=dead, timeout=20, capture_output=True).returncode != 0
    finally:
        out = stop(proc)
    assert "Traceback" not in out, out


def test_container_command_refuses_to_start_without_keys(runtime: Stage, tmp_path: Path) -> None:
    """The image binds 0.0.0.0: without MESHWAVE_API_KEYS the server must refuse to start."""
    require_stack()
    argv = container_argv(runtime)
    cmd = [sys.executable, "-m", "service.cli", *argv[1:]]
    cmd[cmd.index("--data-dir") + 1] = str(tmp_path)
    env = _env(runtime, tmp_path, MESHWAVE_PORT=str(free_port()))
    res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=30)  # fmt: skip
    assert res.returncode != 0
    assert "MESHWAVE_API_KEYS" in res.stderr + res.stdout
