"""Export the service's OpenAPI document to openapi/openapi.json.

python openapi/export.py           # (re)write the file
python openapi/export.py --check   # exit 1 if the file differs from the app (drift)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402

SPEC = HERE / "openapi.json"


def spec() -> dict[str, Any]:
    """The OpenAPI document of the app (settings do not change it; none are read from env)."""
    schema: dict[str, Any] = create_app(Settings.model_construct()).openapi()
    return schema


def render() -> str:
    return json.dumps(spec(), indent=2, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--check", action="store_true", help="fail if the file is out of date")
    p.add_argument("--output", type=Path, default=SPEC)
    args = p.parse_args(argv)
    text = render()
    if args.check:
        current = args.output.read_text() if args.output.exists() else ""
        if current != text:
            print(f"{args.output} is out of date: run python openapi/export.py", file=sys.stderr)
            return 1
        return 0
    args.output.write_text(text)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
