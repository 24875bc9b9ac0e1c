"""Write ballbot_rt/protocol/_codec_gen.py, the DBC's codec as a typed module mypyc can compile.

    python tools/gen_codec.py            # from hw_config/ballbot.dbc
    python tools/gen_codec.py --check    # exit 1 if the committed module is stale

The text comes from ``ballbot_rt.protocol.codec.generated_module_source`` (the generator
the codec also ``exec``s at run time); docs/DESIGN.md §4.6.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ballbot_rt.errors import BallbotError
from ballbot_rt.fileio import write_bytes_atomic
from ballbot_rt.protocol.codec import GENERATED_MODULE, generated_module_source

ROOT = Path(__file__).resolve().parent.parent


def main(argv: list[str] | None = None) -> int:
    """Write (or with ``--check`` compare) the generated codec module; 0 = up to date."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dbc", type=Path, default=ROOT / "hw_config" / "ballbot.dbc")
    ap.add_argument("--out", type=Path, default=ROOT / GENERATED_MODULE)
    ap.add_argument("--check", action="store_true", help="compare only; exit 1 if it differs")
    args = ap.parse_args(argv)
    try:
        text = generated_module_source(args.dbc)
    except (BallbotError, OSError) as exc:  # a bad DBC: one line, exit 2, nothing written
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.check:
        same = args.out.is_file() and args.out.read_text(encoding="utf-8") == text
        print(f"{args.out}: {'up to date' if same else 'STALE: run python tools/gen_codec.py'}")
        return 0 if same else 1
    try:
        write_bytes_atomic(args.out, text.encode("utf-8"))
    except OSError as exc:
        print(f"error: {args.out}: cannot write: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} ({len(text.splitlines())} lines) from {args.dbc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
