"""Run the service under uvicorn (`python -m service.server`, or `meshwave serve`)."""

from __future__ import annotations

import argparse
import logging
import re
import sys
from pathlib import Path

import uvicorn
from pydantic import ValidationError

from service.app import create_app
from service.settings import Settings, describe_errors, is_loopback

log = logging.getLogger("meshwave.service")


class _RedactTokens(logging.Filter):
    """Keep read tokens out of the access log."""

    _pat = re.compile(r"(token=)[^&\s\"]+")

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(
                self._pat.sub(r"\1REDACTED", a) if isinstance(a, str) else a for a in record.args
            )
        return True


def load_settings(data_dir: Path | None = None, workers: int | None = None) -> Settings:
    """Settings from the environment plus overrides; exits with the reasons when invalid."""
    overrides: dict[str, object] = {}
    if data_dir is not None:
        overrides["data_dir"] = Path(data_dir)
    if workers is not None:
        overrides["workers"] = workers
    try:
        return Settings(**overrides)  # type: ignore[arg-type]
    except ValidationError as exc:
        lines = describe_errors(exc)
        for field in overrides:  # an override came from the command line, not the environment
            env = f"MESHWAVE_{field.upper()}"
            lines = [f"--{field.replace('_', '-')}" + ln[len(env) :] if ln.startswith(env) else ln
                     for ln in lines]  # fmt: skip
        raise SystemExit("meshwave: invalid settings:\n  " + "\n  ".join(lines)) from None


def check_bind(host: str, settings: Settings) -> None:
    """Refuse a non-loopback address when no API key is configured."""
    if settings.open_mode and not is_loopback(host):
        raise SystemExit(
            f"meshwave: refusing to listen on {host!r} without API keys; set MESHWAVE_API_KEYS "
            "or bind to 127.0.0.1"
        )


def run(host: str, port: int, data_dir: Path | None, workers: int | None) -> None:
    """Start the service with uvicorn; blocks until it stops."""
    settings = load_settings(data_dir, workers)
    check_bind(host, settings)
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(levelname)s %(name)s: %(message)s"
    )
    if settings.open_mode:
        log.warning(
            "no API keys configured (MESHWAVE_API_KEYS): running OPEN, without authentication; "
            "listening on loopback %s only",
            host,
        )
    else:
        log.info(
            "API keys configured: %d (ids %s)", len(settings.api_keys), ", ".join(settings.key_ids)
        )
    log.info(
        "data directory %s, %d encoder worker(s)", settings.data_dir.resolve(), settings.workers
    )
    logging.getLogger("uvicorn.access").addFilter(_RedactTokens())
    uvicorn.run(
        create_app(settings),
        host=host,
        port=port,
        log_level=settings.log_level,
        timeout_graceful_shutdown=5,
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m service.server", description=__doc__)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--data-dir", type=Path, default=None)
    p.add_argument("--workers", type=int, default=None, help="encoder worker processes")
    args = p.parse_args(argv)
    run(args.host, args.port, args.data_dir, args.workers)
    return 0


if __name__ == "__main__":
    sys.exit(main())
