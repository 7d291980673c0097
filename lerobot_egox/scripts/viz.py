"""``egox-viz``: a rerun recording of one EgoX episode, saved as ``.rrd`` (headless) or served to a web viewer.

    egox-viz --root DIR --episode 0 --save episode0.rrd
    egox-viz --root DIR --episode 0 --serve [--web_port 9090]

Open a saved recording with ``rerun episode0.rrd``. See docs/visualization.md for the entities.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from lerobot_egox.errors import EgoXDataError


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``egox-viz``; returns the process exit code."""
    parser = argparse.ArgumentParser(prog="egox-viz", description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, required=True, help="EgoX dataset directory")
    parser.add_argument("--episode", type=int, default=0, help="episode index")
    out = parser.add_mutually_exclusive_group(required=True)
    out.add_argument("--save", type=Path, help="write the recording to this .rrd file")
    out.add_argument("--serve", action="store_true", help="serve the recording to a web viewer until Ctrl-C")
    parser.add_argument("--web_port", type=int, default=None, help="web viewer port with --serve")
    args = parser.parse_args(argv)

    from lerobot_egox import visualization

    try:
        if args.save is not None:
            visualization.record_episode(args.root, args.episode, save=args.save)
            print(f"wrote {args.save}")
            return 0
        import rerun as rr

        rec = rr.RecordingStream("egox", recording_id=f"{args.root.name}-episode-{args.episode}")
        uri = rec.serve_grpc()
        rr.serve_web_viewer(web_port=args.web_port, open_browser=False, connect_to=uri)
        visualization.log_episode(rec, args.root, args.episode)
        print(f"serving episode {args.episode} of {args.root} at {uri}; Ctrl-C to stop")
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        return 0
    except (EgoXDataError, FileNotFoundError, ValueError) as err:
        print(f"egox-viz: error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
