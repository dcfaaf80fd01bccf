"""Long fuzz run of every reader: the harness of tests/test_fuzz.py with a large budget.

Usage::

    PYTHONPATH=src python benchmarks/fuzz_long.py                  # 2000 inputs per seed
    PYTHONPATH=src python benchmarks/fuzz_long.py -n 20000 --start 40 --only nrrd,mha
    PYTHONPATH=src python benchmarks/fuzz_long.py --isolate        # fork every input (slower)
    PYTHONPATH=src python benchmarks/fuzz_long.py --atheris nifti  # coverage-guided, if atheris installs

Inputs ``start .. start+n-1`` of each seed are the same for every run (the
test uses 0..39), so a failure line ``seed #i`` is reproduced by
``test_fuzz.feed(seed, test_fuzz.mutated(seed, i), work)``. Failing inputs are
also saved under ``--save`` (default ``fuzz-failures/``) as
``<seed>-<i>-<name>``. Exit status 1 when anything but a result or an
McubeError came out.

``--atheris SEED`` runs atheris (``pip install atheris``, Apache-2.0; it
needs a compiler, so it is optional) with that seed file as the corpus and
the same allowed outcomes; stop it with Ctrl-C or ``--runs``.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "src")]

import test_fuzz as F  # noqa: E402  (the harness lives with its test)


def _seeds(work: Path, only: str | None) -> list[F.Seed]:
    seeds = F.generated_seeds(work / "seeds") + F.shared_seeds()
    if only:
        wanted = set(only.split(","))
        seeds = [s for s in seeds if s.label in wanted]
        missing = wanted - {s.label for s in seeds}
        if missing:
            sys.exit(f"unknown seed(s): {', '.join(sorted(missing))}")
    return seeds


def run_budget(args) -> int:
    with tempfile.TemporaryDirectory(prefix="mcube-fuzz-") as tmp:
        work = Path(tmp)
        seeds = _seeds(work, args.only)
        print(f"{len(seeds)} seeds x {args.n} inputs (from #{args.start})", flush=True)
        t0 = time.perf_counter()
        all_failures = []
        for seed in seeds:
            ts = time.perf_counter()
            failures, stats = F.fuzz([seed], args.n, work, start=args.start, isolate=True if args.isolate else None)
            counts = {k: v for k, v in sorted(stats[seed.label].items()) if not k.startswith("_")}
            print(f"{seed.label:24s} {time.perf_counter() - ts:7.1f} s  slowest {stats[seed.label]['_max_s']:.3f} s  "
                  f"{stats[seed.label]['_paths']} paths {counts}", flush=True)
            for f in failures[:20]:
                print(f"    {f}", flush=True)
            all_failures += [(seed, f) for f in failures]
        if all_failures and args.save:
            out = Path(args.save)
            out.mkdir(parents=True, exist_ok=True)
            for seed, f in all_failures:
                (out / f"{seed.label}-{f.index}-{seed.name}").write_bytes(F.mutated(seed, f.index))
            print(f"saved {len(all_failures)} failing input(s) to {out}/")
        print(f"{len(all_failures)} failure(s) in {time.perf_counter() - t0:.0f} s")
        return 1 if all_failures else 0


def run_atheris(args) -> int:
    try:
        import atheris
    except ImportError:
        sys.exit("atheris is not installed (pip install atheris); the plain run needs nothing extra")
    from mcube.errors import McubeError

    work = Path(tempfile.mkdtemp(prefix="mcube-atheris-"))
    (seed,) = _seeds(work, args.atheris)

    def one_input(data: bytes) -> None:
        try:
            F.feed(seed, data, work / "w")
        except McubeError:
            pass

    atheris.instrument_all()
    argv = [sys.argv[0], f"-runs={args.runs}"] if args.runs else [sys.argv[0]]
    corpus = work / "corpus"
    corpus.mkdir()
    (corpus / seed.name).write_bytes(seed.data)
    atheris.Setup(argv + [str(corpus)], one_input)
    atheris.Fuzz()
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=2000, help="inputs per seed (default 2000)")
    ap.add_argument("--start", type=int, default=0, help="first input index (the test covers 0-39)")
    ap.add_argument("--only", help="comma-separated seed labels (see tests/test_fuzz.py)")
    ap.add_argument("--isolate", action="store_true", help="fork for every input, not only native readers")
    ap.add_argument("--save", default="fuzz-failures", help="folder for failing inputs ('' = do not save)")
    ap.add_argument("--atheris", metavar="SEED", help="coverage-guided fuzzing of one seed with atheris")
    ap.add_argument("--runs", type=int, default=0, help="atheris: stop after this many inputs")
    args = ap.parse_args()
    return run_atheris(args) if args.atheris else run_budget(args)


if __name__ == "__main__":
    sys.exit(main())
