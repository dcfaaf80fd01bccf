"""Batch throughput: cases per minute with 1 and 2 local workers.

The case tree is built in a temporary folder from ``../shared/data`` without
copying it: the ct-pancreas series is linked file by file into several case
folders (each one case, bone at iso 300), beside symbolic links to the
TotalSegmentator CT NIfTIs. Also measures the peak memory of one worker on
the pancreas CT, the figure that calibrates the memory estimate in
:mod:`mcube.batch.discover`.

Run: ``PYTHONPATH=src python benchmarks/bench_batch.py [--copies 4] [--workers 1,2]``
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import mcube_source

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
CT_SERIES = DATA / "ct-pancreas" / "series"
TS = DATA / "totalsegmentator"
TS_FILES = ["example_ct.nii.gz", "example_ct_sm.nii.gz"]


def build_tree(root: Path, copies: int) -> int:
    """Link ``copies`` pancreas CT cases and the TotalSegmentator CTs under ``root``; returns the case count."""
    n = 0
    for c in range(copies):
        case = root / f"pancreas{c + 1:02d}" / "ct"
        case.mkdir(parents=True)
        for f in sorted(CT_SERIES.iterdir()):
            (case / f.name).symlink_to(f)
        n += 1
    for name in TS_FILES:
        if (TS / name).exists():
            d = root / "totalseg"
            d.mkdir(exist_ok=True)
            (d / name).symlink_to(TS / name)
            n += 1
    return n


def peak_rss_one_case(outdir: Path, extra: list[str]) -> dict:
    """Peak RSS of a fresh process running one pancreas case (what one worker needs)."""
    code = (
        "import resource, sys, json\n"
        "from mcube.options import ExtractOptions\n"
        "from mcube.job import run_extract\n"
        "from mcube.batch.discover import discover_cases\n"
        f"d = discover_cases({str(CT_SERIES.parent)!r}, 'series')\n"
        "c = d.cases[0]\n"
        f"opts = ExtractOptions.merged({{'iso': 300}}, json.loads({json.dumps(json.dumps(_opts(extra)))}))\n"
        f"run_extract(c.input, {str(outdir) + '/'!r}, opts, overwrite=True)\n"
        "print(json.dumps({'peak_rss': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,"
        " 'voxels': c.voxels, 'estimate': c.est_bytes}))\n"
    )
    env = mcube_source.child_env()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _opts(extra: list[str]) -> dict:
    # Only what this benchmark passes: --smooth N / --decimate F.
    vals = {}
    for flag, val in zip(extra[::2], extra[1::2]):
        key = {"--smooth": "smooth", "--decimate": "decimate"}[flag]
        vals[key] = int(val) if key == "smooth" else float(val)
    return vals


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--copies", type=int, default=4, help="linked copies of the pancreas CT series")
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    ap.add_argument("--smooth", default=None)
    ap.add_argument("--decimate", default=None)
    args = ap.parse_args()
    if not CT_SERIES.is_dir():
        sys.exit(f"shared data not found at {CT_SERIES}")
    extra = []
    if args.smooth is not None:
        extra += ["--smooth", args.smooth]
    if args.decimate is not None:
        extra += ["--decimate", args.decimate]
    env = mcube_source.child_env()
    rows = []
    with tempfile.TemporaryDirectory(prefix="mcube-bench-batch-") as tmp:
        tmp = Path(tmp)
        n = build_tree(tmp / "cases", args.copies)
        mem = peak_rss_one_case(tmp / "one", extra)
        for w in [int(v) for v in args.workers.split(",")]:
            out = tmp / f"out{w}"
            t0 = time.perf_counter()
            res = subprocess.run([sys.executable, "-m", "mcube", "-q", "batch", str(tmp / "cases"), "-o", str(out),
                                  "--iso", "300", "--workers", str(w), *extra], capture_output=True, text=True, env=env)
            wall = time.perf_counter() - t0
            man = json.loads((out / "manifest.json").read_text())
            ok = man["summary"]["ok"]
            case_s = sorted(r["seconds"] for r in man["cases"] if r["seconds"] is not None)
            rows.append((w, n, ok, wall, 60.0 * ok / wall, case_s[len(case_s) // 2] if case_s else float("nan"),
                         res.returncode))
    print(f"\nmcube batch on {n} cases ({args.copies} x ct-pancreas 512x512x134 + {len(TS_FILES)} TotalSegmentator "
          f"CTs), iso 300, {os.cpu_count()} CPUs")
    print(f"{'workers':>7} {'cases':>5} {'ok':>3} {'wall s':>7} {'cases/min':>9} {'median case s':>13} {'exit':>4}")
    for w, n_, ok, wall, cpm, med, rc in rows:
        print(f"{w:>7} {n_:>5} {ok:>3} {wall:>7.1f} {cpm:>9.1f} {med:>13.1f} {rc:>4}")
    print(f"\none pancreas case in a fresh process: peak RSS {mem['peak_rss'] / 2**20:.0f} MB for "
          f"{mem['voxels'] / 1e6:.1f} M voxels ({(mem['peak_rss']) / mem['voxels']:.1f} B/voxel incl. interpreter); "
          f"batch estimate {mem['estimate'] / 2**20:.0f} MB")


if __name__ == "__main__":
    main()
