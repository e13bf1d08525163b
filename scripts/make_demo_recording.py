#!/usr/bin/env python3
"""Write the synthetic demo recording and its ground truth.

    scripts/make_demo_recording.py [--out data/demo.csv] [--duration S] [--seed N] [--rate HZ]

Writes ``<out>`` in DESIGN.md's CSV interchange format (t,v1,v2,v3,v4) and
``<stem>.truth.csv`` (t,x,y,force: one row per true pulse). The default
output is ``data/demo.csv`` under the repository root; folders are created.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--out", type=Path, default=ROOT / "data" / "demo.csv", help="output CSV (default: data/demo.csv)"
    )
    ap.add_argument("--duration", type=float, default=20.0, help="seconds (default 20)")
    ap.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    ap.add_argument("--rate", type=float, default=10000.0, help="sample rate in Hz (default 10000)")
    args = ap.parse_args(argv)

    try:
        import bioai2d  # noqa: F401
    except ImportError:  # run from a checkout without `pip install -e .`
        sys.path.insert(0, str(ROOT))
    from bioai2d.errors import Bioai2dError
    from bioai2d.sensor.demo_recording import generate

    try:
        rec = generate(duration=args.duration, rate=args.rate, seed=args.seed)
        csv, truth = rec.write(args.out)
    except Bioai2dError as err:
        print(f"make_demo_recording: {err}", file=sys.stderr)
        return 2
    print(
        f"wrote {csv} ({rec.samples.shape[0]} samples at {rec.rate:g} Hz) "
        f"and {truth} ({rec.truth_t.size} pulses)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
