"""``egox-validate --root DIR [--repair]``: check that the stock LeRobotDataset loads a dataset and that it keeps the
EgoX contract; every violation is printed with file, episode, frame and field, and the exit code is 1 on any.

``--repair`` restores what stock LeRobot dataset tools (``lerobot-edit-dataset`` delete_episodes, split, merge)
drop or leave stale: the per-embodiment statistics in ``meta/stats.json`` and ``meta/egox.json``, both recomputed
from the data. It writes nothing when the dataset has other violations.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter

from lerobot_egox.errors import EgoXDataError
from lerobot_egox.repair import blocking_violations, repair_dataset
from lerobot_egox.scripts.flags import add_flag
from lerobot_egox.statistics import REPAIR_COMMAND
from lerobot_egox.validation import Violation, describe_error, validate_dataset


def _report(root: str, violations: list[Violation], limit: int) -> None:
    """Print the violations (at most ``limit``), a count by kind, and the repair command when it fixes them all."""
    limit = limit or len(violations)
    for violation in violations[:limit]:
        print(violation)
    if len(violations) > limit:
        print(f"... and {len(violations) - limit} more (--max_report 0 prints all)")
    kinds = Counter(v.field.split("[")[0] + ": " + v.message.split(" (")[0].split("; ")[0] for v in violations)
    print(f"\n{len(violations)} violations in {root}:")
    for kind, count in kinds.most_common():
        print(f"  {count:8d}  {kind}")
    if not blocking_violations(violations):
        print(f"every one is restored from the data by `{REPAIR_COMMAND.format(root=root)}`")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="egox-validate", description=__doc__)
    parser.add_argument("--root", required=True, help="dataset root (the folder holding meta/, data/, videos/)")
    add_flag(
        parser,
        "--max_report",
        deprecated="--max-report",
        type=int,
        default=200,
        help="violations to print (0 = all); all are counted",
    )
    parser.add_argument(
        "--repair",
        action="store_true",
        help="recompute the per-embodiment statistics and meta/egox.json from the data (what stock tools drop)",
    )
    args = parser.parse_args(argv)
    try:
        violations = repair_dataset(args.root) if args.repair else validate_dataset(args.root)
    except EgoXDataError as err:
        print(f"egox-validate: error: {err}", file=sys.stderr)
        return 1
    except Exception as err:  # a dataset broken in a way no check foresaw: one line, never a traceback
        print(f"egox-validate: checking {args.root} stopped: {describe_error(err)}", file=sys.stderr)
        return 1
    if violations:
        _report(args.root, violations, args.max_report)
        return 1
    restored = "per-embodiment statistics and meta/egox.json restored; " if args.repair else ""
    print(f"{args.root}: {restored}conforms to the EgoX contract")
    return 0


if __name__ == "__main__":
    sys.exit(main())
