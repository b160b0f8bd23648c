"""A finished run without its weights: the manifest and its curves, small enough for git.

    python examples/keep_curves.py RUN DEST

The logic lives in :mod:`esc_cli.base.keep` (``esc study`` keeps every run it finishes the same
way); this is its command line. DEST gets the run's manifest, with the same id,
``runtime.weights`` false and only the curves listed; ``esc verify DEST`` and
``esc eval --runs DEST`` accept it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from esc_cli.base.artifacts import EscError
from esc_cli.base.keep import keep_curves


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("dest", type=Path)
    args = parser.parse_args()
    try:
        print(keep_curves(args.run, args.dest))
    except EscError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
