"""``bioai2d simulate``: a scenario on a sensor profile -> a recording with its ground truth.

    bioai2d simulate --scenario S --out REC [--profile P] [--seed N] [--participants N] [--duration S]

The recording format follows ``REC``'s extension: ``.csv`` is DESIGN.md's CSV
interchange with sidecars (``REC.truth.csv``: every pulse's t, x, y, force,
phase, charge, current; ``REC.gestures.csv``: every gesture's t_start, t_end,
gesture, emotion, participant, ...; ``REC.annotations.jsonl``: dropped-sample
spans), the profile in a ``# bioai2d-profile:`` comment; ``.mcap`` is the
native format (its pulse and gesture annotation tracks), when installed.

The profile is ``--profile``, else the scenario's ``profile:``, else the
packaged default. The command reports how much faster than real time the
signal was generated (writing the file excluded).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .errors import UserError

HELP = "simulate the pad: a scenario on a sensor profile -> a recording with its ground truth"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", required=True, metavar="S", help="scenario YAML (see scenarios/)")
    p.add_argument("--out", required=True, metavar="REC", help="recording to write (.csv, or .mcap)")
    p.add_argument("--profile", metavar="P", help="sensor profile YAML, or a packaged one by name: default, coffee_ring, dense "
                   "(default: the scenario's, else the packaged default)")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument("--participants", type=int, metavar="N", help="override the number of participants")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")


def _write_native(path: Path, result) -> list[Path]:
    try:
        from .recording import write_recording
    except ImportError:
        raise UserError.at(path, 0, "the native recording format is not available in this install; write .csv") from None
    write_recording(path, result.samples, result.rate, result.profile.to_dict(),
                    pulses=result.pulse_rows(), gestures=result.gesture_rows(), comments=result.comments())
    return [path]


#: Output writers by lower-case extension: (result, path) -> files written.
WRITERS = {
    ".csv": lambda path, result: result.write_csv(path),
    ".mcap": _write_native,
}


def run(args: argparse.Namespace) -> int:
    from .sensor.profile import default_profile, load_profile
    from .sensor.scenario import check_against, load_scenario
    from .sensor.simulator import simulate

    out = Path(args.out)
    writer = WRITERS.get(out.suffix.lower())
    if writer is None:
        raise UserError.at(out, 0, f"unsupported recording format ({out.suffix or 'no extension'}); "
                                   f"supported: {', '.join(sorted(WRITERS))}")
    sc_path = Path(args.scenario)
    scenario = load_scenario(sc_path)
    if args.profile:
        profile = load_profile(args.profile)
    elif scenario.profile:
        p = Path(scenario.profile).expanduser()
        profile = load_profile(p if p.is_absolute() else sc_path.parent / p)
    else:
        profile = default_profile()
    check_against(scenario, (profile.pad.width, profile.pad.height), str(sc_path))
    if args.participants is not None:
        if args.participants < 1:
            raise UserError("--participants: must be at least 1")
        scenario = scenario.model_copy(update={"participants": scenario.participants.model_copy(
            update={"count": args.participants})})
    if args.duration is not None and not args.duration > 0:
        raise UserError("--duration: must be positive")
    if scenario.artefacts.drops.fill == "gap" and out.suffix.lower() == ".csv":
        raise UserError.at(sc_path, 0, "artefacts.drops.fill: 'gap' cannot be written as CSV (its t must be "
                                       "uniform); use hold or zero")
    t0 = time.perf_counter()
    result = simulate(profile, scenario, seed=args.seed, duration=args.duration)
    gen = time.perf_counter() - t0
    files = writer(out, result)
    wrote = time.perf_counter() - t0 - gen
    n_rel = int((result.pulses.phase == "release").sum())
    print(f"simulated {result.duration:g} s ({result.samples.shape[0]} samples at {result.rate:g} Hz): "
          f"{len(result.gestures)} gestures, {len(result.pulses)} pulses ({n_rel} releases), "
          f"profile {profile.name}, seed {result.seed}", file=sys.stderr)
    print(f"generated in {gen:.3g} s ({result.duration / max(gen, 1e-9):.0f}x real time); "
          f"wrote {', '.join(map(str, files))} in {wrote:.3g} s", file=sys.stderr)
    return 0
