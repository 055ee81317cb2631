"""A real S3-protocol server for the tests: moto's standalone server (`python -m moto.server`)
in its own process on a free loopback port, reached over HTTP by the production client code
(`service.storage.s3`, boto3). Each test gets its own bucket."""

from __future__ import annotations

import contextlib
import importlib.util
import os
import secrets
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from tests.service_helpers import free_port

S3_ENV = {
    "AWS_ACCESS_KEY_ID": "meshwave-test",
    "AWS_SECRET_ACCESS_KEY": "meshwave-test-secret",
    "AWS_DEFAULT_REGION": "us-east-1",
}


def _have_moto_server() -> bool:
    return all(importlib.util.find_spec(m) is not None for m in ("moto", "flask", "boto3"))


@dataclass
class S3Server:
    endpoint: str
    proc: subprocess.Popen[bytes]

    @property
    def env(self) -> dict[str, str]:
        """The variables a process needs to reach this server, as boto3 reads them."""
        return {**S3_ENV, "AWS_ENDPOINT_URL": self.endpoint}

    def new_bucket(self) -> str:
        """A fresh, empty bucket (created with boto3, as an operator would)."""
        import boto3

        name = "mw-" + secrets.token_hex(6)
        client = boto3.session.Session().client(
            "s3",
            endpoint_url=self.endpoint,
            aws_access_key_id=S3_ENV["AWS_ACCESS_KEY_ID"],
            aws_secret_access_key=S3_ENV["AWS_SECRET_ACCESS_KEY"],
            region_name=S3_ENV["AWS_DEFAULT_REGION"],
        )
        client.create_bucket(Bucket=name)
        return name


@contextlib.contextmanager
def s3_server(log_dir: Path) -> Iterator[S3Server]:
    """Start moto's S3 server process and stop it afterwards."""
    if not _have_moto_server():
        if os.environ.get("CI") == "true":
            pytest.fail("moto[server] is not installed (pip install -e '.[dev]'), needed in CI")
        pytest.skip("moto[server] is not installed (pip install -e '.[dev]')")
    port = free_port()
    log = open(log_dir / "moto.log", "ab")  # noqa: SIM115 - closed below
    env = {k: v for k, v in os.environ.items() if not k.startswith("AWS_")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
        stdout=log, stderr=subprocess.STDOUT, env=env,
    )  # fmt: skip
    endpoint = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 30
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"moto server exited: {(log_dir / 'moto.log').read_text()}")
            try:
                httpx.get(endpoint + "/", timeout=1.0)
                break
            except httpx.TransportError:
                if time.monotonic() > deadline:
                    raise TimeoutError("moto server did not start in 30 s") from None
                time.sleep(0.05)
        yield S3Server(endpoint, proc)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
        log.close()


@contextlib.contextmanager
def aws_env(server: S3Server) -> Iterator[None]:
    """This process's environment pointed at `server` (as a deployment would set it)."""
    saved = {k: os.environ.get(k) for k in server.env}
    os.environ.update(server.env)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
