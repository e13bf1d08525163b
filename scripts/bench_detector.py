"""Micro-benchmark of the spike detector alone, in CPU time (issue 9).

The bench's touched recording (``bioai2d.bench.common.recordings``), bandpassed
as the touchpad scene does (default bandpass, one pass over the whole array:
the filter's output does not depend on its blocks), is fed to
:class:`bioai2d.dsp.spikes.SpikeDetector` with the scene's settings in blocks of
each size given; the best of ``--repeats`` runs' process time is printed, per
60 s of signal. ``--save`` / ``--compare`` pickle the events of the first block
size and compare another build's events against them (indices and detection
values exactly, fit values to a relative tolerance)::

    .venv/bin/python scripts/bench_detector.py --blocks 1000 100 --repeats 5
    .venv/bin/python scripts/bench_detector.py --save /tmp/ev.pkl
    .venv/bin/python scripts/bench_detector.py --compare /tmp/ev.pkl

``--against FILE`` runs another version of the module (e.g. ``git show
HEAD:bioai2d/dsp/spikes.py > /tmp/old_spikes.py``) alternately with this one,
in the same process, and prints both and their ratio: on a shared machine the
ratio is steadier than either figure.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import pickle
import sys
import time

# isort: off
import bioai2d  # noqa: F401  (before numpy: it pins BLAS to one thread, as the daemon runs)
import numpy as np
# isort: on

from bioai2d.bench.common import recordings
from bioai2d.dsp.bandpass import BandpassFilter
from bioai2d.dsp.spikes import DetectorConfig, SpikeDetector


def run(y: np.ndarray, cfg: DetectorConfig, block: int, fit: bool = True, gate: bool = True, module=None):
    det = (module.SpikeDetector(module.DetectorConfig(**vars(cfg)), 4, gate=gate, fit=fit) if module is not None
           else SpikeDetector(cfg, 4, gate=gate, fit=fit))
    out = []
    for i in range(0, y.shape[0], block):
        out += det.step(i, y[i : i + block])
    return out + det.flush()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of touched signal")
    ap.add_argument("--blocks", type=int, nargs="+", default=[1000, 100], help="block sizes in samples")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-fit", action="store_true", help="fit=False (the classifier's front end)")
    ap.add_argument("--no-gate", action="store_true", help="gate=False (correlations at every window end)")
    ap.add_argument("--save", help="pickle the events (first block size) here")
    ap.add_argument("--compare", help="compare the events against this pickle")
    ap.add_argument("--against", help="another version of bioai2d/dsp/spikes.py to time alternately")
    args = ap.parse_args()
    other = None
    if args.against:
        spec = importlib.util.spec_from_file_location("bioai2d.dsp._spikes_against", args.against)
        other = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = other  # (its dataclasses look their module up)
        spec.loader.exec_module(other)

    rec = recordings(args.duration)["touched"]
    y = BandpassFilter(rec.rate).process(rec.samples)
    cfg = DetectorConfig.from_ms(rec.rate, floor=2e-5)  # configs/touchpad.yaml
    per60 = 60.0 / args.duration
    print(f"load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}; {args.duration:g} s touched, "
          f"fit={not args.no_fit} gate={not args.no_gate}")
    events = None
    for block in args.blocks:
        best, best_other = float("inf"), float("inf")
        for _ in range(args.repeats):
            t0 = time.process_time()
            ev = run(y, cfg, block, fit=not args.no_fit, gate=not args.no_gate)
            best = min(best, time.process_time() - t0)
            if other is not None:
                t0 = time.process_time()
                run(y, cfg, block, fit=not args.no_fit, gate=not args.no_gate, module=other)
                best_other = min(best_other, time.process_time() - t0)
        if events is None:
            events = ev
        line = f"block {block:5d} samples: {best * 1e3 * per60:7.1f} ms CPU per 60 s ({len(ev)} events)"
        if other is not None:
            line += f"; --against: {best_other * 1e3 * per60:7.1f} ms, ratio {best_other / best:.2f}"
        print(line)
    if args.save:
        with open(args.save, "wb") as f:
            pickle.dump(events, f)
    if args.compare:
        with open(args.compare, "rb") as f:
            ref = pickle.load(f)
        def key(e):
            return (e.index, e.amplitudes, e.snr, e.noise, e.channel_noise)

        assert [key(e) for e in events] == [key(e) for e in ref], "detection differs"
        worst = {"fit": 0.0, "fit_noise": 0.0, "pulse_snr": 0.0, "misfit": 0.0}
        for e, r in zip(events, ref):
            for name, w in worst.items():
                a, b = np.atleast_1d(getattr(e, name)), np.atleast_1d(getattr(r, name))
                assert a.shape == b.shape, name
                if a.size:
                    worst[name] = max(w, float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300))))
        print(f"compare: {len(ref)} events, detection identical; worst relative difference "
              + ", ".join(f"{k} {v:.2g}" for k, v in worst.items()))

if __name__ == "__main__":
    main()
