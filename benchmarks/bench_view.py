"""Latency of `mcube view`: slider moved -> new surface on screen, in headless Chromium.

Starts ``mcube view --no-browser`` as users do, opens the page in Debian's
chromium (driven as in tests/test_view_browser.py, WebGL on SwiftShader: no
GPU), waits for the first full surface and its figures, then moves the slider
the way a drag does (one ``input`` event per position, 0.25 s apart) and
records, per move, the time from the event to the frame after the new
geometry was drawn (the page's own ``performance.now()``), split into
fetch (request + extraction + transfer), upload/draw and the server's share.
The last row is the release (``change``): the full-resolution surface.

Cases: the pancreas CT (../shared/data/ct-pancreas/series, 512x512x134; target
<= 300 ms) and a 512x512x300 int16 CT-like volume (bench_extract.ct_like,
0.8x0.8x1 mm; target <= 600 ms).

    python benchmarks/bench_view.py [--rounds N]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO / "tests"), str(REPO / "benchmarks")]
import mcube_source  # noqa: E402

mcube_source.use()
os.environ.update(mcube_source.child_env())

from browser import Browser, find_chromium  # noqa: E402
from test_view_browser import measure_latency, start_view  # noqa: E402

PANCREAS = REPO.parent / "shared" / "data" / "ct-pancreas" / "series"
ISOS = (250, 350, 200, 400, 320, 280, 450, 300, 220, 380)


def run_case(b: Browser, name: str, path: Path, target: float, extra=(), rounds: int = 1) -> None:
    drags, full = [], []
    for _ in range(rounds):
        p, url = start_view(path, *extra)
        try:
            res = measure_latency(b, url, ISOS)
        finally:
            p.terminate()
            p.wait(30)
        drags += res[:-1]
        full.append(res[-1])
    ms = [r["ms"] for r in drags]
    med = statistics.median(ms)
    print(f"\n{name}: {len(ms)} slider moves (coarse surface while dragging)")
    print(f"  {'iso':>5} {'faces':>8} {'total':>7} {'fetch':>7} {'server':>7} {'draw':>6}")
    for r in drags:
        print(f"  {r['iso']:5.0f} {r['faces']:8d} {r['ms']:7.0f} {r['fetch_ms']:7.0f} {r['server_ms']:7.0f} "
              f"{r['upload_draw_ms']:6.0f}")
    print(f"  median {med:.0f} ms, p90 {np.percentile(ms, 90):.0f} ms, max {max(ms):.0f} ms "
          f"(target <= {target:.0f}: {'met' if med <= target else 'MISSED'})")
    for r in full:
        print(f"  release (full surface, {r['faces']} faces): {r['ms']:.0f} ms")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=1, help="server+page starts per case")
    args = ap.parse_args()
    if find_chromium() is None:
        print("bench_view: no chromium (apt-get install chromium)")
        return 1
    load = os.getloadavg()[0]
    print(f"bench_view {time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores, load {load:.1f}")
    with Browser(size=(1200, 800)) as b, tempfile.TemporaryDirectory() as tmp:
        if PANCREAS.is_dir():
            run_case(b, "ct-pancreas 512x512x134", PANCREAS, 300, rounds=args.rounds)
        else:
            print(f"(no {PANCREAS}: pancreas case skipped)")
        from bench_extract import ct_like

        big = Path(tmp) / "ct512x300.npy"
        np.save(big, ct_like((512, 512, 300)))
        run_case(b, "CT-like 512x512x300 int16", big, 600, ("--spacing", "0.8,0.8,1.0"), rounds=args.rounds)
    print(f"\nload at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
