"""``ballbot-rt replay RUN_DIR [--hw OTHER.yaml] [--plot PNG]``: a recorded run's sensor
frames through the controller again, open loop; every frame it sends compared bit for bit
with the recorded one (docs/DESIGN.md §10).

Exit: 0 every frame identical (one summary line), 1 a difference (the first: cycle,
message, signal, recorded vs replayed), 2 bad input (one line, nothing written).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from .common import EXIT_OK, check_out_path

EXIT_DIFFERS = 1

EPILOG = """\
examples:
  ballbot-rt replay runs/20261215-120000-1m_diag             # reproduces every command?
  ballbot-rt replay RUN_DIR --hw /tmp/other_gains.yaml --plot diff.png

With --hw the run's sensor frames go through the controller with that YAML's gains and
limits (same DBC, ids, nodes, rate): how its commands would have differed (open loop —
the recorded robot does not react to them).
Exit: 0 identical, 1 the commands differ (first difference printed), 2 bad input.
"""


def add_parser(sub: Any) -> None:
    """Add the ``replay`` subcommand to ``sub``."""
    p = sub.add_parser(
        "replay",
        help="feed a run's recorded frames through the controller; compare its commands",
        description="Replay a run directory's can.log through the controller (the real "
        "loop, link, safety monitor and control laws; no simulator) cycle by cycle and "
        "compare every frame it sends with the recorded one, bit for bit.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.add_argument("--hw", metavar="FILE", help="replay with this hardware YAML instead")
    p.add_argument("--plot", metavar="PNG", help="recorded vs replayed currents to PNG")
    p.set_defaults(func=cmd_replay)


def cmd_replay(args: argparse.Namespace) -> int:
    """``ballbot-rt replay``: exit 0 if every replayed frame equals the recorded one, else 1."""
    from ..app.replay import format_result, load_recording, plot_currents, replay

    png = check_out_path(args.plot, "--plot") if args.plot else None
    rec = load_recording(args.run_dir, args.hw)  # bad input: one line, exit 2
    res = replay(rec)
    if png is not None:
        title = f"{Path(args.run_dir).name}: recorded vs replayed" + (
            f" with {Path(args.hw).name}" if args.hw else ""
        )
        plot_currents(res, png, title)
    for line in format_result(res, Path(args.run_dir), args.hw):
        print(line)
    if png is not None:
        print(f"  figure {png}")
    return EXIT_OK if res.difference is None else EXIT_DIFFERS
