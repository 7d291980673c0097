"""``egox-merge --roots A B ... --out DIR``: merge EgoX datasets (LeRobot's aggregation plus meta/egox.json).

Every input must pass ``egox-validate``. On any failure it prints one line naming the dataset and the problem,
exits 1 and leaves nothing under ``--out``.
"""

from __future__ import annotations

import argparse
import sys

from lerobot_egox.errors import EgoXDataError
from lerobot_egox.library_output import quiet_library_output
from lerobot_egox.merging import merge_datasets

EXIT_INTERRUPTED = 130  # the shell's code for a run stopped by Ctrl-C


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="egox-merge", description=__doc__)
    parser.add_argument("--roots", nargs="+", required=True, help="EgoX dataset roots to merge")
    parser.add_argument("--out", required=True, help="root of the merged dataset (must not exist)")
    parser.add_argument("--repo_id", default=None, help="repo id of the merged dataset (default local/<out name>)")
    args = parser.parse_args(argv)
    quiet_library_output()
    try:
        out = merge_datasets(args.roots, args.out, args.repo_id)
    except (EgoXDataError, OSError) as err:
        print(f"egox-merge: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"egox-merge: interrupted; nothing was written to {args.out}", file=sys.stderr)
        return EXIT_INTERRUPTED
    print(f"merged {len(args.roots)} datasets into {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
