"""``bioai2d convert IN OUT``: between the native recording format and CSV interchange, by extension.

CSV → native takes the CSV's comment lines (as ``comment`` annotations, and the
``# bioai2d-profile: {...}`` line as the sensor profile) and the sidecars
beside it (``<stem>.truth.csv``, ``.gestures.csv``, ``.labels.csv``,
``.annotations.jsonl``, ``.events.jsonl``). Native → CSV writes the samples and
those sidecars where there is something to put in them. Native → native
rewrites a damaged or unfinished recording as a complete one (what could be
read of it). See :mod:`bioai2d.recording.interchange`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .errors import UserError

HELP = "convert a recording between the native format (.mcap) and CSV interchange (.csv), by extension"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", metavar="IN", help="recording to read (.mcap or .csv)")
    p.add_argument("output", metavar="OUT", help="recording to write (.mcap or .csv)")
    p.add_argument("--force", action="store_true", help="replace OUT if it exists")


def run(args: argparse.Namespace) -> int:
    from .recording.interchange import convert

    out = Path(args.output)
    if out.resolve() == Path(args.input).resolve():
        raise UserError.at(out, 0, "the output is the input file")
    if out.exists() and not args.force:
        raise UserError.at(out, 0, "already exists (use --force to replace it)")
    for path in convert(args.input, out):
        print(path)
    return 0
