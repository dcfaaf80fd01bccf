"""Whole-command benchmark: `mcube extract` vs dicom2stl on the shared pancreas CT.

    python benchmarks/bench_pipeline.py [--series PATH] [--repeat 3]

Each tool runs as its own process (what users time), measured for wall time
and peak RSS (resource.getrusage of the child). dicom2stl is skipped with a
note when it is not installed (`pip install dicom2stl`). Also reports the
manifoldness of each tool's STL (mcube's own check), since a fast broken mesh
is no win. Times drift +-50 % on shared machines: compare the ratios.
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SERIES = REPO.parent / "shared" / "data" / "ct-pancreas" / "series"


def run_child(cmd: list[str]) -> tuple[float, float, int]:
    """(wall seconds, peak RSS MB of this child, return code)."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    return wall, ru.ru_maxrss / 1024.0, p.returncode


def check(stl: Path) -> str:
    from mcube.check import check_mesh
    from mcube.io.mesh_read import read_mesh

    r = check_mesh(read_mesh(stl))
    return "print-ready" if r.print_ready else "; ".join(r.problems)[:90]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--series", type=Path, default=DEFAULT_SERIES)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--iso", type=float, default=300)
    args = ap.parse_args()
    if not args.series.exists():
        sys.exit(f"no input at {args.series}")
    tmp = Path(tempfile.mkdtemp(prefix="mcube-bench-"))
    mcube = [sys.executable, "-m", "mcube", "-q", "extract", str(args.series), "--iso", str(args.iso),
             "--overwrite", "-o"]
    tools = {
        "mcube (defaults)": mcube + [str(tmp / "mcube.stl")],
        "mcube --raw": mcube + [str(tmp / "mcube_raw.stl"), "--raw"],
        "mcube --engine fast": mcube + [str(tmp / "mcube_fast.stl"), "--engine", "fast"],
    }
    d2s = shutil.which("dicom2stl")
    if d2s:
        # Its defaults, with shrinking off (the FIELD-NOTES comparison).
        tools["dicom2stl"] = [d2s, "-i", str(args.iso), "-x", "-o", str(tmp / "d2s.stl"), str(args.series)]
    else:
        print("note: dicom2stl not installed (pip install dicom2stl); skipped")
    subprocess.run(tools["mcube --raw"], check=False, capture_output=True)  # warm numba/disk caches
    rows = []
    for name, cmd in tools.items():
        walls, rss = [], []
        for _ in range(args.repeat):
            w, r, rc = run_child(cmd)
            if rc != 0:
                print(f"{name}: exit {rc}")
                break
            walls.append(w)
            rss.append(r)
        if not walls:
            continue
        out = Path(cmd[cmd.index("-o") + 1])
        rows.append((name, statistics.median(walls), max(rss), check(out) if out.exists() else "no output"))
    ref = dict((r[0], r[1]) for r in rows).get("dicom2stl")
    print(f"\ninput {args.series} at iso {args.iso:g}; {os.cpu_count()} cores; median of {args.repeat}")
    print(f"{'tool':24s} {'wall s':>8s} {'peak MB':>8s} {'vs dicom2stl':>12s}  mesh")
    for name, w, r, q in rows:
        ratio = f"{w / ref:.2f}x" if ref else "-"
        print(f"{name:24s} {w:8.2f} {r:8.0f} {ratio:>12s}  {q}")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
