"""``egox-validate --root DIR``: check that the stock LeRobotDataset loads a dataset and that it keeps the EgoX
contract; every violation is printed with file, episode, frame and field, and the exit code is 1 on any."""

from __future__ import annotations

import argparse
import sys
from collections import Counter

from lerobot_egox.scripts.flags import add_flag
from lerobot_egox.validation import describe_error, validate_dataset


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
    args = parser.parse_args(argv)
    try:
        violations = validate_dataset(args.root)
    except Exception as err:  # a dataset broken in a way no check foresaw: one line, never a traceback
        print(f"egox-validate: checking {args.root} stopped: {describe_error(err)}", file=sys.stderr)
        return 1
    limit = args.max_report or len(violations)
    for violation in violations[:limit]:
        print(violation)
    if len(violations) > limit:
        print(f"... and {len(violations) - limit} more (--max_report 0 prints all)")
    if violations:
        kinds = Counter(v.field.split("[")[0] + ": " + v.message.split(" (")[0] for v in violations)
        print(f"\n{len(violations)} violations in {args.root}:")
        for kind, count in kinds.most_common():
            print(f"  {count:8d}  {kind}")
        return 1
    print(f"{args.root}: conforms to the EgoX contract")
    return 0


if __name__ == "__main__":
    sys.exit(main())
