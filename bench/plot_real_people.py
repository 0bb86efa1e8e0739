"""Draw the real-people benchmark's operating curves from a result file, without re-running it.

``bench/bench_real_people.py`` draws them itself at the end of a run (``real_people.png`` beside
its JSON); this redraws them from any ``real_people*.json``.

Usage: ``.venv/bin/python bench/plot_real_people.py [RESULT.json] [-o FILE.png]`` (default: the
shipped ``bench/results/real_people.json``, the PNG beside it).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tools.viz.real_people import plot_operating_curves

RESULT = Path(__file__).resolve().parent / "results" / "real_people.json"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("result", nargs="?", type=Path, default=RESULT, help=f"result file (default {RESULT})")
    ap.add_argument("-o", "--output", type=Path, help="PNG to write (default: beside the result, .png)")
    args = ap.parse_args(argv)
    try:
        doc = json.loads(args.result.read_text())
    except (OSError, ValueError) as exc:
        print(f"plot_real_people: cannot read {args.result}: {exc}", file=sys.stderr)
        return 1
    try:
        out = plot_operating_curves(doc, args.output or args.result.with_suffix(".png"))
    except ValueError as exc:
        print(f"plot_real_people: {args.result}: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
