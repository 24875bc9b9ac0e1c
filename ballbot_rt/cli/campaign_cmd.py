"""``ballbot-rt campaign SPEC.yaml``: a scenario matrix of lockstep runs, in parallel.

    ballbot-rt campaign SPEC.yaml [--workers N | --dask tcp://HOST:8786] [--out DIR]
                       [--keep all|failing|none] [--resume] [--quiet]

Exit codes: 0 every scenario met its criteria (also a SIGINT/SIGTERM stop: finished
scenarios are kept, ``--resume`` continues), 2 bad spec or arguments (one line, nothing
run), 3 some scenario failed its criteria. docs/DESIGN.md §11.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from ..errors import UsageError
from .common import EXIT_FAULT, EXIT_OK, bounded_int, defer_signals, phase

EPILOG = """\
examples:
  ballbot-rt campaign campaigns/robustness.yaml --workers 2 --out runs/robustness
  ballbot-rt campaign campaigns/robustness.yaml --out runs/robustness --resume
  ballbot-rt campaign campaigns/smoke.yaml --dask tcp://scheduler:8786 --keep none

The spec's matrix (plans × axes × faults × pushes) is refused before anything runs when
it is larger than its max_scenarios. Results: DIR/results.jsonl (one line per finished
scenario, survives a kill), DIR/results.csv, DIR/report.png, DIR/envelope.json; run dirs
under DIR/runs per --keep. With --dask the workers must see DIR and the plan files
(shared file system).
Exit: 0 all passed, 1 internal error, 2 bad input, 3 some scenario failed.
"""


#: Bound of --workers (a local pool larger than this is a typo).
MAX_WORKERS = 256


def add_parser(sub: Any) -> None:
    """Add the ``campaign`` subcommand to ``sub``."""
    p = sub.add_parser(
        "campaign",
        help="a scenario matrix of lockstep runs with pass/fail criteria, in parallel",
        description="Run a validation campaign: every scenario of the spec's matrix "
        "(plans × config axes × faults × pushes) is a lockstep run with the simulator, "
        "judged by the spec's criteria.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("spec", metavar="SPEC.yaml", help="campaign spec (see campaigns/)")
    p.add_argument(
        "--workers",
        type=bounded_int(1, MAX_WORKERS, what="a worker count"),
        metavar="N",
        help=f"local worker processes, 1..{MAX_WORKERS} (default: the CPU count)",
    )
    p.add_argument(
        "--dask", metavar="ADDR", help="run on a Dask distributed scheduler (tcp://HOST:8786)"
    )
    p.add_argument(
        "--out", metavar="DIR", help="output directory (default runs/campaign-<spec name>)"
    )
    p.add_argument(
        "--keep",
        default="failing",
        metavar="all|failing|none",
        help="which scenarios' run dirs to keep (default failing; checked by the campaign)",
    )
    p.add_argument(
        "--resume", action="store_true", help="continue an interrupted campaign in --out"
    )
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar, no summary")
    p.set_defaults(func=cmd_campaign)


def cmd_campaign(args: argparse.Namespace) -> int:
    """``ballbot-rt campaign``: run the matrix; 0 all passed, 3 some failed."""
    from ..app.campaign import check_keep, format_result, load_spec, run_campaign
    from .common import check_log_dir

    if args.dask and args.workers:
        raise UsageError("--workers is for local workers: with --dask the cluster decides")
    check_keep(args.keep)
    spec = load_spec(args.spec)
    out = check_log_dir(args.out or os.path.join("runs", f"campaign-{spec.name}"), "--out")
    workers = args.workers or os.cpu_count() or 1
    with phase(f"during the campaign: finished scenarios are in {out}/results.jsonl (--resume)"):
        res = run_campaign(
            spec,
            out,
            workers=workers,
            dask=args.dask,
            keep=args.keep,
            resume=args.resume,
            progress=None if args.quiet else sys.stderr,
        )
    with defer_signals():
        if not args.quiet:
            print(format_result(res))
    return EXIT_FAULT if res.failed else EXIT_OK
