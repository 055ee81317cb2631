"""PostgreSQL for the tests: the server at 127.0.0.1:5432 (user postgres, trust), each test its
own database (created, dropped after); skipped with the reason when the server is absent, a
failure when CI=true. `TcpProxy` stands between the service and PostgreSQL so that a test can
make the database unreachable (a real network cut) and bring it back."""

from __future__ import annotations

import contextlib
import importlib.util
import os
import secrets
import socket
import threading
from collections.abc import Iterator

import pytest

PG_HOST = os.environ.get("MESHWAVE_TEST_PG_HOST", "127.0.0.1")
PG_PORT = int(os.environ.get("MESHWAVE_TEST_PG_PORT", "5432"))
ADMIN_URL = f"postgresql://postgres@{PG_HOST}:{PG_PORT}/postgres"


def _absent(reason: str) -> None:
    if os.environ.get("CI") == "true":
        pytest.fail(f"PostgreSQL is needed in CI: {reason}")
    pytest.skip(reason)


def require_postgres() -> None:
    """Skip (fail in CI) unless psycopg is installed and the server answers."""
    if (
        importlib.util.find_spec("psycopg") is None
        or importlib.util.find_spec("psycopg_pool") is None
    ):
        _absent("psycopg / psycopg-pool are not installed (pip install -e '.[postgres]')")
    import psycopg

    try:
        with psycopg.connect(ADMIN_URL, connect_timeout=3):
            pass
    except psycopg.OperationalError as exc:
        _absent(f"no PostgreSQL server at {PG_HOST}:{PG_PORT}: {str(exc).strip()}")


@contextlib.contextmanager
def fresh_database() -> Iterator[str]:
    """A new empty database; yields its URL, drops it afterwards."""
    require_postgres()
    import psycopg

    name = "meshwave_test_" + secrets.token_hex(6)
    with psycopg.connect(ADMIN_URL, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield f"postgresql://postgres@{PG_HOST}:{PG_PORT}/{name}"
    finally:
        with psycopg.connect(ADMIN_URL, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


class TcpProxy:
    """A loopback TCP relay to (host, port). `cut()` closes every relayed connection and
    refuses new ones (the database is unreachable); `restore()` accepts again, same port."""

    def __init__(self, host: str, port: int) -> None:
        self.target = (host, port)
        self._listener: socket.socket | None = None
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self.port = 0
        self._listen()

    def _listen(self) -> None:
        ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        ls.bind(("127.0.0.1", self.port))
        ls.listen(64)
        self.port = ls.getsockname()[1]
        self._listener = ls
        threading.Thread(target=self._accept, args=(ls,), daemon=True).start()

    def _accept(self, ls: socket.socket) -> None:
        while True:
            try:
                client, _ = ls.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(self.target, timeout=5)
            except OSError:
                client.close()
                continue
            upstream.settimeout(None)
            with self._lock:
                self._conns += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)

    @property
    def url_host(self) -> str:
        return f"127.0.0.1:{self.port}"

    def cut(self) -> None:
        if self._listener is not None:
            with contextlib.suppress(OSError):  # wakes the thread blocked in accept (Linux)
                self._listener.shutdown(socket.SHUT_RDWR)
            self._listener.close()
            self._listener = None
        with self._lock:
            conns, self._conns = self._conns, []
        for s in conns:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def restore(self) -> None:
        if self._listener is None:
            self._listen()

    def close(self) -> None:
        self.cut()


def via_proxy(url: str, proxy: TcpProxy) -> str:
    """`url` with its host:port replaced by the proxy's."""
    return url.replace(f"@{PG_HOST}:{PG_PORT}/", f"@{proxy.url_host}/")
