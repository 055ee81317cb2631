"""Coverage-guided fuzzing of one harness with atheris (libFuzzer for Python).

    python -m tests.fuzz.run TARGET [--seconds 60] [--work DIR] [-- LIBFUZZER_ARGS...]
    python -m tests.fuzz.run TARGET --work DIR --merge tests/fuzz/corpus/TARGET
    python -m tests.fuzz.run --list

The codec's Python functions (every module under codec/) are instrumented for coverage; its
numba kernels run compiled and uninstrumented (atheris cannot see inside machine code, and an
instrumented function no longer compiles), i.e. they are exercised, not guided.

The corpus: DIR (default: a temporary folder; new inputs are written there) plus the seeds
(tests/fuzz/targets.py) and tests/fuzz/corpus/TARGET/. A crash writes DIR/crash-<sha1>; copy it
into tests/fuzz/corpus/TARGET/ once fixed, where tests/test_fuzz_corpus.py replays it.
Per input: 10 s of CPU time (a TimeoutError, written as a crash input like any other; CPU
time, not wall time, so that a loaded machine does not make slow inputs out of fast ones),
120 s of wall time (libFuzzer's own timeout, for a hang inside a compiled kernel), 2 GB RSS
(a hang and a huge allocation are crashes too).
"""

from __future__ import annotations

import argparse
import hashlib
import signal
import sys
import tempfile
import types
from pathlib import Path

CPU_TIMEOUT_S = 10
WALL_TIMEOUT_S = 120


def instrument_codec() -> int:
    """Add atheris coverage instrumentation to every plain Python function and method of the
    loaded codec and service modules (not the numba kernels); returns how many."""
    import atheris

    from codec.jit import LazyKernel

    done: set[int] = set()

    def visit(fn: object, module: str) -> None:
        if isinstance(fn, LazyKernel):
            return
        if isinstance(fn, (staticmethod, classmethod)):
            fn = fn.__func__
        if isinstance(fn, property):
            for f in (fn.fget, fn.fset):
                if f is not None:
                    visit(f, module)
            return
        if isinstance(fn, types.FunctionType) and fn.__module__ == module and id(fn) not in done:
            done.add(id(fn))
            atheris.instrument_func(fn)

    for name, mod in list(sys.modules.items()):
        if not (name == "codec" or name.startswith(("codec.", "service."))) or mod is None:
            continue
        for value in list(vars(mod).values()):
            if isinstance(value, type) and value.__module__ == name:
                for attr in vars(value).values():
                    visit(attr, name)
            else:
                visit(value, name)
    return len(done)


def seed_dir(target: str, d: Path) -> Path:
    """The target's seeds written to folder `d` (one file each)."""
    from tests.fuzz.targets import MAX_LEN, TARGETS

    d.mkdir(parents=True, exist_ok=True)
    for data in TARGETS[target].seeds():
        if len(data) <= MAX_LEN:
            (d / hashlib.sha1(data).hexdigest()).write_bytes(data)
    return d


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("target", nargs="?")
    ap.add_argument("--list", action="store_true", help="list the targets")
    ap.add_argument("--seconds", type=int, default=60, help="total fuzzing time")
    ap.add_argument("--work", type=Path, help="corpus folder new inputs go to")
    ap.add_argument("--scratch", type=Path, help="folder for the seeds and the reader inputs "
                    "(default: a new temporary one, left behind: libFuzzer exits the process)")
    ap.add_argument("--merge", type=Path, help="instead of fuzzing, add to this folder the inputs "
                    "of the corpus that reach new coverage (libFuzzer -merge=1)")
    ap.add_argument("libfuzzer", nargs="*", help="more libFuzzer flags (after --)")
    args = ap.parse_args(argv)

    import atheris

    from codec.jit import warm_up
    from tests.fuzz import targets as t

    if args.list or not args.target:
        print("\n".join(t.TARGETS))
        return
    target = t.TARGETS[args.target]
    warm_up()  # the kernels compiled (or loaded from the cache) before instrumenting
    tmp = args.scratch or Path(tempfile.mkdtemp(prefix=f"meshwave-fuzz-{target.name}-"))
    t.use_scratch(tmp / "files")
    seeds = seed_dir(target.name, tmp / "seeds")
    import codec.coder  # noqa: F401  (every decoder module loaded before instrumenting)
    import codec.io.registry  # noqa: F401
    import codec.segments  # noqa: F401
    import service.jobs.budget  # noqa: F401  (the upload_probe target's)

    count = instrument_codec()
    work = args.work or tmp / "corpus"
    work.mkdir(parents=True, exist_ok=True)
    committed = t.CORPUS / target.name
    dirs = [str(work), str(seeds)] + ([str(committed)] if committed.is_dir() else [])
    merge = []
    if args.merge is not None:
        args.merge.mkdir(parents=True, exist_ok=True)
        dirs, merge = [str(args.merge), *dirs], ["-merge=1"]
    print(f"fuzzing {target.name}: {count} codec functions instrumented, corpus {dirs}",
          file=sys.stderr, flush=True)

    def on_timeout(signum: int, frame: object) -> None:
        raise TimeoutError(f"one input took more than {CPU_TIMEOUT_S} s of CPU time")

    signal.signal(signal.SIGPROF, on_timeout)

    def one_input(data: bytes) -> None:
        signal.setitimer(signal.ITIMER_PROF, CPU_TIMEOUT_S)
        try:
            t.run(target, data)
        finally:
            signal.setitimer(signal.ITIMER_PROF, 0)

    flags = [sys.argv[0], f"-max_total_time={args.seconds}", f"-timeout={WALL_TIMEOUT_S}",
             "-rss_limit_mb=2048", f"-max_len={t.MAX_LEN}", f"-artifact_prefix={work}/",
             "-print_final_stats=1", *merge, *args.libfuzzer, *dirs]
    atheris.Setup(flags, one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
