"""``egox-convert``: convert human or robot recordings into an EgoX dataset, optionally pushing it to the hub.

    egox-convert egodex --src EGODEX_DIR --root OUT [--repo_id USER/NAME]
    egox-convert hand_tracking --src FILE_OR_DIR --root OUT
    egox-convert lerobot --src LEROBOT_ROOT --embodiment xarm7 --mapping mapping.json --root OUT

Common flags: ``--image_size H W``, ``--skip_bad``, ``--resume``, ``--overwrite``, ``--shard_episodes N``,
``--push_to_hub [--private]``, ``--no_progress``. See docs/converters.md.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from pathlib import Path

from lerobot_egox import layout
from lerobot_egox.dataset_converters.run import DEFAULT_SHARD_EPISODES, SourceEpisode, convert, output_location
from lerobot_egox.dataset_converters.source_checks import check_confidence_threshold
from lerobot_egox.errors import EgoXDataError
from lerobot_egox.hand_retargeting import RETARGET_HANDS, retarget_settings


def _threshold(text: str) -> float:
    try:
        return check_confidence_threshold(float(text))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{err} ({text!r})") from None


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
    human = argparse.ArgumentParser(add_help=False)
    human.add_argument(
        "--confidence_threshold",
        type=_threshold,
        default=0.5,
        help="tracking confidence in [0, 1] below which data is masked",
    )
    human.add_argument(
        "--retarget_hand",
        choices=RETARGET_HANDS,
        default=None,
        help="also store the fingertips retargeted to this robot's hand joints as ee_joints",
    )
    sub = parser.add_subparsers(dest="converter", required=True)
    egodex = sub.add_parser("egodex", parents=[common, human], help="EgoDex HDF5 + MP4 tree")
    egodex.add_argument("--camera_convention", choices=("opencv", "opengl"), default="opencv")
    sub.add_parser("hand_tracking", parents=[common, human], help="generic hand-tracking npz/HDF5 + MP4 episodes")
    robot = sub.add_parser("lerobot", parents=[common], help="a local LeRobotDataset (v3.0 or v2.1)")
    robot.add_argument("--embodiment", required=True, help="EgoX embodiment name of the robot")
    robot.add_argument("--mapping", type=Path, required=True, help="JSON mapping of columns, model and sites")
    robot.add_argument("--src_repo_id", default=None, help="repo id of the source dataset (default local/<src name>)")
    return parser


def _episodes(args: argparse.Namespace, image_size: tuple[int, int]) -> tuple[list[SourceEpisode], str, dict]:
    """The source episodes, the source description and the settings recorded in ``meta/egox.json``."""
    if args.converter == "egodex":
        from lerobot_egox.dataset_converters import egodex

        settings = {"confidence_threshold": args.confidence_threshold, "camera_convention": args.camera_convention}
        episodes = egodex.source_episodes(
            args.src, image_size, args.confidence_threshold, args.camera_convention, args.retarget_hand
        )
        return episodes, f"egodex:{args.src.absolute()}", settings | retarget_settings(args.retarget_hand)
    if args.converter == "hand_tracking":
        from lerobot_egox.dataset_converters import hand_tracking

        settings = {"confidence_threshold": args.confidence_threshold}
        episodes = hand_tracking.source_episodes(args.src, image_size, args.confidence_threshold, args.retarget_hand)
        return episodes, f"hand_tracking:{args.src.absolute()}", settings | retarget_settings(args.retarget_hand)
    from lerobot_egox.dataset_converters import lerobot_robot

    episodes, settings = lerobot_robot.source_episodes(
        args.src, args.embodiment, args.mapping, image_size, src_repo_id=args.src_repo_id, work=args.root
    )
    return episodes, f"lerobot:{args.src.absolute()}", settings


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``egox-convert``; returns the process exit code."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.push_to_hub and not args.repo_id:
        parser.error("--push_to_hub needs --repo_id USER/NAME")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    image_size = (args.image_size[0], args.image_size[1])
    try:
        with output_location(args.root, args.overwrite):
            try:
                episodes, source, settings = _episodes(args, image_size)
                if not episodes:
                    raise EgoXDataError("no source episodes found", file=str(args.src))
                summary = convert(
                    episodes,
                    args.root,
                    source=source,
                    settings=settings,
                    repo_id=args.repo_id,
                    image_size=image_size,
                    skip_bad=args.skip_bad,
                    resume=args.resume,
                    overwrite=args.overwrite,
                    shard_episodes=args.shard_episodes,
                    progress=not args.no_progress,
                )
            finally:
                if args.converter == "lerobot":
                    from lerobot_egox.dataset_converters.lerobot_robot import remove_v30_copies

                    remove_v30_copies(args.root.absolute())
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
