"""A short fuzz run of every harness, for CI: `python -m tests.fuzz.ci [--seconds 8] [TARGET...]`.

With atheris: each target is fuzzed by tests/fuzz/run.py in its own process for `--seconds`
(coverage-guided, seeded with the goldens/generated files and tests/fuzz/corpus/TARGET/).
Without it (no wheel for this platform): a seeded random mutation loop over the same seeds and
corpus for the same time, not coverage-guided (says so). Exits non-zero on the first target
that crashes, hangs or runs out of memory, naming the input that did it; prints one line of
figures per target (executions, coverage where known).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import random
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tests.fuzz.targets import CORPUS, MAX_LEN, ROOT, TARGETS, run

_SPLICES = [b"\x00", b"\xff", b"\xff\xff\xff\x7f", b"0", b"-", b"9999999999", b"nan", b'"', b"{"]


def _stat(log: str, name: str) -> int | None:
    m = re.search(rf"stat::{name}:\s+(\d+)", log)
    return int(m.group(1)) if m else None


def fuzz_atheris(
    target: str, seconds: int, work: Path, runs: int | None = None
) -> tuple[bool, str]:
    """(ok, one-line figures) of `seconds` of tests/fuzz/run.py on `target`.

    With `runs`, libFuzzer stops after that many inputs, with a fixed seed and hash seed: the
    same inputs are tried on every machine (a CI gate that passes or fails the same way every
    time), `seconds` being only a cap."""
    scratch = Path(tempfile.mkdtemp(prefix=f"meshwave-fuzz-{target}-"))
    cmd = [sys.executable, "-m", "tests.fuzz.run", "--seconds", str(seconds),
           "--work", str(work), "--scratch", str(scratch), "--", target]  # fmt: skip
    env = dict(os.environ)
    if runs is not None:
        cmd += [f"-runs={runs}", "-seed=1"]
        env["PYTHONHASHSEED"] = "0"
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    try:
        p = subprocess.run(
            cmd, cwd=ROOT, capture_output=True, text=True, timeout=seconds + 300, env=env
        )
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime
    log = p.stderr
    cov = re.findall(r"cov: (\d+) ft: (\d+) corp: (\d+)", log)
    execs = _stat(log, "number_of_executed_units")
    rss = _stat(log, "peak_rss_mb")
    c, f, n = cov[-1] if cov else ("?", "?", "?")
    budget = f"{seconds} s" if runs is None else f"{runs} runs, seed 1 (cap {seconds} s)"
    line = (f"{target}: {execs} executions, {budget} ({cpu:.0f} s CPU incl. start-up), "
            f"coverage {c} edges / {f} features, "
            f"corpus {n} inputs, peak RSS {rss} MB")
    if p.returncode != 0:
        art = re.findall(r"Test unit written to (\S+)", log)
        tail = "\n".join(log.splitlines()[-40:])
        return False, f"{line}; FAILED (exit {p.returncode}, input {art})\n{tail}"
    return True, line


def _mutate(data: bytes, rng: random.Random) -> bytes:
    b = bytearray(data or b"\x00")
    for _ in range(rng.randint(1, 4)):
        kind = rng.randrange(5)
        at = rng.randrange(len(b)) if b else 0
        if kind == 0:
            del b[at:]
        elif kind == 1 and b:
            b[at] ^= 1 << rng.randrange(8)
        elif kind == 2:
            b[at : at + 4] = rng.randbytes(rng.randint(1, 4))
        elif kind == 3:
            b[at:at] = rng.choice(_SPLICES)
        else:
            n = rng.randint(1, 64)
            b[at : at + n] = b""
        if not b:
            b = bytearray(b"\x00")
    return bytes(b[:MAX_LEN])


def fuzz_random(target: str, seconds: int, runs: int | None = None) -> tuple[bool, str]:
    """The fallback without atheris: random mutations of the seeds and corpus, in process."""
    t = TARGETS[target]
    pool = [s for s in t.seeds() if len(s) <= MAX_LEN]
    d = CORPUS / target
    if d.is_dir():
        pool += [f.read_bytes() for f in sorted(d.iterdir())]
    rng = random.Random(target)
    n, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < seconds and (runs is None or n < runs):
        data = _mutate(rng.choice(pool), rng)
        n += 1
        try:
            run(t, data)
        except Exception as e:  # noqa: BLE001
            work = Path(tempfile.mkdtemp(prefix="meshwave-fuzz-crash-"))
            (work / "crash").write_bytes(data)
            return False, f"{target}: {n} executions; FAILED on {work / 'crash'}: {e!r}"
    return True, f"{target}: {n} executions (random mutation, not coverage-guided)"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("targets", nargs="*", default=list(TARGETS))
    ap.add_argument("--seconds", type=int, default=8, help="per target")
    ap.add_argument("--runs", type=int, help="per target: stop after this many inputs, with "
                    "fixed seeds (the same inputs on every machine); --seconds is then a cap")
    ap.add_argument("--work", type=Path, help="keep the corpora here (WORK/TARGET)")
    args = ap.parse_args(argv)
    guided = importlib.util.find_spec("atheris") is not None
    if not guided:
        print("atheris is not installed: random mutation instead of coverage-guided fuzzing")
    work = args.work or Path(tempfile.mkdtemp(prefix="meshwave-fuzz-ci-"))
    failed = 0
    for target in args.targets:
        if guided:
            ok, line = fuzz_atheris(target, args.seconds, work / target, args.runs)
        else:
            ok, line = fuzz_random(target, args.seconds, args.runs)
        print(line, flush=True)
        failed += not ok
    if not failed and args.work is None:
        shutil.rmtree(work, ignore_errors=True)  # kept when a crash input is in it
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
