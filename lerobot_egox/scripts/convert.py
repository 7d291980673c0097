"""``egox-convert``: convert human or robot recordings into an EgoX dataset, optionally pushing it to the hub.

    egox-convert egodex --src EGODEX_DIR --root OUT [--repo_id USER/NAME]
    egox-convert hand_tracking --src FILE_OR_DIR --root OUT
    egox-convert lerobot --src LEROBOT_ROOT --embodiment xarm7 --mapping mapping.json --root OUT

One subcommand per source registered in :mod:`lerobot_egox.dataset_converters.sources`, with that source's own
flags. Common flags: ``--image_size H W``, ``--skip_bad``, ``--resume``, ``--overwrite``, ``--shard_episodes N``,
``--push_to_hub [--private]``, ``--no_progress``. See docs/converters.md.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from pathlib import Path

from lerobot_egox import layout
from lerobot_egox.dataset_converters.run import DEFAULT_SHARD_EPISODES, convert, output_location
from lerobot_egox.dataset_converters.sources import converter_sources
from lerobot_egox.errors import EgoXDataError
from lerobot_egox.library_output import quiet_library_output


def _at_least(minimum: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer of at least {minimum}, got {text!r}")
        return value

    return parse


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="egox-convert", description=__doc__.split("\n\n")[0])
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--src", type=Path, required=True, help="source file or directory")
    common.add_argument("--root", type=Path, required=True, help="output EgoX dataset directory (must not exist)")
    common.add_argument("--repo_id", default=None, help="dataset repo id (default local/<root name>)")
    common.add_argument(
        "--image_size",
        type=_at_least(layout.MIN_VIDEO_SIZE),
        nargs=2,
        default=list(layout.DEFAULT_IMAGE_SIZE),
        metavar=("H", "W"),
        help=f"output image size in pixels (at least {layout.MIN_VIDEO_SIZE})",
    )
    common.add_argument(
        "--skip_bad", action="store_true", help="skip bad episodes (listed at the end) instead of failing"
    )
    common.add_argument("--resume", action="store_true", help="continue an interrupted run with the same settings")
    common.add_argument("--overwrite", action="store_true", help="replace an existing --root once conversion succeeds")
    common.add_argument(
        "--shard_episodes", type=_at_least(1), default=DEFAULT_SHARD_EPISODES, help="episodes per resume shard"
    )
    common.add_argument("--push_to_hub", action="store_true", help="publish with LeRobotDataset.push_to_hub")
    common.add_argument("--private", action="store_true", help="create a private hub repo")
    common.add_argument("--no_progress", action="store_true", help="no progress bar")
    sub = parser.add_subparsers(dest="converter", required=True)
    for name, source in converter_sources().items():
        source.add_arguments(sub.add_parser(name, parents=[common], help=source.help))
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``egox-convert``; returns the process exit code."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.push_to_hub and not args.repo_id:
        parser.error("--push_to_hub needs --repo_id USER/NAME")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    quiet_library_output()
    image_size = (args.image_size[0], args.image_size[1])
    source = converter_sources()[args.converter]
    try:
        with output_location(args.root, args.overwrite):
            try:
                read = source.read(args, image_size)
                if not read.episodes:
                    raise EgoXDataError("no source episodes found", file=str(args.src))
                summary = convert(
                    read.episodes,
                    args.root,
                    source=f"{source.name}:{args.src.absolute()}",
                    settings=read.settings,
                    repo_id=args.repo_id,
                    image_size=image_size,
                    skip_bad=args.skip_bad,
                    resume=args.resume,
                    overwrite=args.overwrite,
                    shard_episodes=args.shard_episodes,
                    progress=not args.no_progress,
                )
            finally:
                if source.cleanup is not None:
                    source.cleanup(args)
    except (EgoXDataError, OSError, ValueError) as err:
        print(f"egox-convert: error: {err}", file=sys.stderr)
        return 1
    print(summary.describe())
    if args.push_to_hub:
        from lerobot_egox.dataset_converters.hub import push_dataset

        push_dataset(args.root, args.repo_id, private=args.private or None)
        print(f"pushed {args.root} to the hub as {args.repo_id}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
