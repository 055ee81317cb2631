"""Line coverage of the codec's Python code by a corpus: `python -m tests.fuzz.linecov DIR...`;
`python -m tests.fuzz.linecov --minimize OUT DIR` copies into OUT the smallest inputs of DIR
that together run every line transition (pair of consecutive lines) DIR's inputs run.

Each DIR is `<somewhere>/<target>/` (a target's corpus, e.g. tests/fuzz/corpus/mwv or a
campaign's work folder); its inputs go through the harness with a line tracer on. Printed per
module: the lines run within the functions the inputs entered at least once (how deep into
their checks and branches the corpus gets; functions never entered, e.g. the encoder's, are not
counted) and how many functions were entered, in codec/ and service/. The numba kernels run
compiled: not traced.
"""

from __future__ import annotations

import inspect
import sys
import types
from collections import defaultdict
from pathlib import Path

from tests.fuzz.targets import ROOT, TARGETS, run

CODEC = ROOT / "codec"


def main(argv: list[str]) -> None:
    hit: dict[str, set[int]] = defaultdict(set)
    entered: dict[str, set[types.CodeType]] = defaultdict(set)
    prefix = (str(CODEC), str(ROOT / "service"))

    def tracer(frame: types.FrameType, event: str, arg: object) -> object:
        code = frame.f_code
        f = code.co_filename
        if not f.startswith(prefix) or not code.co_flags & inspect.CO_OPTIMIZED:  # functions
            return None  # only, not module or class bodies (run at import)
        entered[f].add(code)
        lines = hit[f]

        def local(frame: types.FrameType, event: str, arg: object) -> object:
            if event == "line":
                lines.add(frame.f_lineno)
            return local

        lines.add(frame.f_lineno)
        return local

    for d in map(Path, argv):
        target = TARGETS[d.name]
        try:  # untraced: a harness's one-time set-up (the band heads are encoded, ...)
            run(target, b"")
        except Exception:  # noqa: BLE001
            pass
        for f in sorted(d.iterdir()):
            data = f.read_bytes()
            sys.settrace(tracer)
            try:
                run(target, data)
            except Exception:  # noqa: BLE001 (a crash input: counted all the same)
                pass
            finally:
                sys.settrace(None)
    total_hit = total = funcs = 0
    rows = []
    for f in sorted(entered):
        lines: set[int] = set()
        for code in entered[f]:
            lines |= {ln for _, _, ln in code.co_lines() if ln is not None}
        n_hit = len(hit[f] & lines)
        total_hit += n_hit
        total += len(lines)
        funcs += len(entered[f])
        rows.append(f"{Path(f).relative_to(ROOT)}: {n_hit}/{len(lines)} lines of the "
                    f"{len(entered[f])} functions entered")
    print("\n".join(rows))
    print(f"total: {total_hit}/{total} lines ({100 * total_hit / max(total, 1):.0f} %) of the "
          f"{funcs} functions entered, in {len(entered)} codec modules")


def _transitions(target: str, data: bytes) -> set[tuple[str, int, int]]:
    out: set[tuple[str, int, int]] = set()
    prefix = (str(CODEC), str(ROOT / "service"))

    def tracer(frame: types.FrameType, event: str, arg: object) -> object:
        f = frame.f_code.co_filename
        if not f.startswith(prefix):
            return None
        last = [frame.f_lineno]

        def local(frame: types.FrameType, event: str, arg: object) -> object:
            if event == "line":
                out.add((f, last[0], frame.f_lineno))
                last[0] = frame.f_lineno
            return local

        return local

    sys.settrace(tracer)
    try:
        run(TARGETS[target], data)
    except Exception:  # noqa: BLE001
        pass
    finally:
        sys.settrace(None)
    return out


def minimize(out: Path, src: Path) -> None:
    """Greedy: inputs by size, each kept when it runs a line transition none kept before did."""
    import hashlib

    out.mkdir(parents=True, exist_ok=True)
    seen: set[tuple[str, int, int]] = set()
    files = sorted((f for f in src.iterdir() if f.is_file()), key=lambda f: f.stat().st_size)
    kept = 0
    for f in files:
        data = f.read_bytes()
        new = _transitions(src.name, data) - seen
        if new:
            seen |= new
            (out / hashlib.sha1(data).hexdigest()).write_bytes(data)
            kept += 1
    print(f"{src.name}: kept {kept} of {len(files)} inputs, {len(seen)} line transitions")


if __name__ == "__main__":
    if sys.argv[1:2] == ["--minimize"]:
        minimize(Path(sys.argv[2]), Path(sys.argv[3]))
    else:
        main(sys.argv[1:])
