"""``egox-viz``: rerun recordings of an EgoX episode or of a policy's rollout, saved as ``.rrd`` or served.

    egox-viz --root DIR --episode 0 --save episode0.rrd
    egox-viz --root DIR --episode 0 --serve [--web_port 9090]
    egox-viz rollout --policy.path=CKPT --embodiment xarm7 --task sort --variant id --seed 0 --save rollout.rrd

Open a saved recording with ``rerun episode0.rrd``. See docs/visualization.md for the entities.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import rerun as rr

from lerobot_egox.errors import EgoXDataError

ROLLOUT_COMMAND = "rollout"


def _add_output(parser: argparse.ArgumentParser) -> None:
    out = parser.add_mutually_exclusive_group(required=True)
    out.add_argument("--save", "--out", dest="save", type=Path, help="write the recording to this .rrd file")
    out.add_argument("--serve", action="store_true", help="serve the recording to a web viewer until Ctrl-C")
    parser.add_argument("--web_port", type=int, default=None, help="web viewer port with --serve")


def _episode_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="egox-viz", description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, required=True, help="EgoX dataset directory")
    parser.add_argument("--episode", type=int, default=0, help="episode index")
    _add_output(parser)
    return parser


def _rollout_parser() -> argparse.ArgumentParser:
    from lerobot_egox.envs.registration import EMBODIMENT_NAMES, TASK_NAMES, VARIANTS

    parser = argparse.ArgumentParser(
        prog=f"egox-viz {ROLLOUT_COMMAND}",
        description="Run a policy checkpoint for one episode in an EgoX MuJoCo task (as lerobot-eval runs it) and "
        "record its images, predicted chunks against the executed EE path, masks, success, score and dreams.",
    )
    parser.add_argument("--policy.path", dest="policy_path", type=Path, required=True, help="pretrained_model dir")
    parser.add_argument("--policy.device", dest="device", default="cpu", help="torch device of the policy")
    parser.add_argument("--embodiment", required=True, choices=EMBODIMENT_NAMES)
    parser.add_argument("--task", required=True, choices=TASK_NAMES)
    parser.add_argument("--variant", default="id", choices=VARIANTS)
    parser.add_argument("--seed", type=int, default=0, help="env seed of the episode (lerobot-eval's --seed)")
    parser.add_argument("--episode_length", type=int, default=0, help="steps; 0: the task's default length")
    _add_output(parser)
    return parser


def _serve(log: Callable[[rr.RecordingStream], object], recording_id: str, web_port: int | None, what: str) -> None:
    rec = rr.RecordingStream("egox", recording_id=recording_id)
    uri = rec.serve_grpc()
    rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=uri)
    log(rec)
    print(f"serving {what} at {uri}; Ctrl-C to stop")
    while True:
        time.sleep(1.0)


def _episode(args: argparse.Namespace) -> None:
    from lerobot_egox import visualization

    if args.save is not None:
        visualization.record_episode(args.root, args.episode, save=args.save)
        print(f"wrote {args.save}")
        return
    what = f"episode {args.episode} of {args.root}"
    recording_id = f"{args.root.name}-episode-{args.episode}"
    _serve(lambda rec: visualization.log_episode(rec, args.root, args.episode), recording_id, args.web_port, what)


def _rollout(args: argparse.Namespace) -> None:
    from lerobot_egox import rollout_view

    rollout = rollout_view.run_rollout(
        args.policy_path, args.embodiment, args.task, args.variant, args.seed, args.episode_length, args.device
    )
    print(f"{args.embodiment}/{args.task}/{args.variant} seed {args.seed}: {rollout.summary()}")
    if args.save is not None:
        rollout_view.record_rollout(rollout, save=args.save)
        print(f"wrote {args.save}")
        return
    recording_id = f"rollout-{args.embodiment}-{args.task}-{args.seed}"
    _serve(lambda rec: rollout_view.log_rollout(rec, rollout), recording_id, args.web_port, "the rollout")


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``egox-viz``; returns the process exit code."""
    argv = sys.argv[1:] if argv is None else argv
    rollout = bool(argv) and argv[0] == ROLLOUT_COMMAND
    args = _rollout_parser().parse_args(argv[1:]) if rollout else _episode_parser().parse_args(argv)
    try:
        if rollout:
            _rollout(args)
        else:
            _episode(args)
        return 0
    except KeyboardInterrupt:
        return 0
    except (EgoXDataError, FileNotFoundError, ValueError) as err:
        print(f"egox-viz: error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
