"""``egox-convert``: convert human or robot recordings into an EgoX dataset, optionally pushing it to the hub.

    egox-convert egodex --src EGODEX_DIR --root OUT [--repo_id USER/NAME]
    egox-convert hand_tracking --src FILE_OR_DIR --root OUT
    egox-convert lerobot --src LEROBOT_ROOT --embodiment xarm7 --mapping mapping.json --root OUT

One subcommand per source registered in :mod:`lerobot_egox.dataset_converters.sources`, with that source's own
flags. Common flags: ``--image_size H W``, ``--skip_bad``, ``--resume``, ``--overwrite``, ``--shard_episodes N``,
``--push_to_hub [--private]``, ``--no_progress``; the shards run in this process, or as the tasks of a datatrove
executor with ``--executor local --workers N`` or ``--executor slurm --partition P [--tasks N] [--time HH:MM:SS]``
(:mod:`lerobot_egox.dataset_converters.distributed`). See docs/converters.md.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from functools import partial
from pathlib import Path

from lerobot_egox import layout
from lerobot_egox.dataset_converters import distributed
from lerobot_egox.dataset_converters.run import (
    DEFAULT_SHARD_EPISODES,
    ConversionSummary,
    convert,
    output_location,
    plan_conversion,
)
from lerobot_egox.dataset_converters.sources import ConverterSource, SourceRead, converter_sources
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


def _add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("datatrove executors (default: the shards run one after another in this process)")
    group.add_argument(
        "--executor",
        choices=("local", "slurm"),
        default=None,
        help="run the shards as datatrove tasks: a process pool here (local) or a Slurm job array (slurm)",
    )
    group.add_argument(
        "--workers",
        type=_at_least(1),
        default=None,
        help="tasks running at once (local: processes, default 1; slurm: array tasks, default no limit)",
    )
    group.add_argument("--tasks", type=_at_least(1), default=None, help="conversion tasks (default one per shard)")
    group.add_argument("--partition", default=None, help="slurm: the partition (required with --executor slurm)")
    group.add_argument("--time", default=distributed.DEFAULT_SLURM_TIME, help="slurm: time limit of one task, HH:MM:SS")
    group.add_argument(
        "--cpus_per_task", type=_at_least(1), default=distributed.DEFAULT_CPUS_PER_TASK, help="slurm: CPUs per task"
    )
    group.add_argument(
        "--mem_per_cpu_gb", type=_at_least(1), default=distributed.DEFAULT_MEM_PER_CPU_GB, help="slurm: GB per CPU"
    )
    group.add_argument("--qos", default="", help="slurm: quality of service (default: the cluster's)")
    group.add_argument("--job_name", default=None, help="slurm: job name (default egox-convert-<root name>)")
    group.add_argument(
        "--env_command",
        default=None,
        help="slurm: shell line preparing the job's environment (default: activate this virtual environment)",
    )
    group.add_argument(
        "--logs_dir",
        type=Path,
        default=None,
        help="slurm: datatrove's logs and Slurm's output, on a shared file system (default .<root name>.convert-logs)",
    )


_SLURM_ONLY = ("partition", "qos", "job_name", "env_command", "logs_dir")


def _check_executor_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if args.executor is None:
        given = [name for name in ("workers", "tasks", *_SLURM_ONLY) if getattr(args, name)]
        if given:
            parser.error(f"--{given[0]} needs --executor local or --executor slurm")
    elif args.executor == "local":
        given = [name for name in _SLURM_ONLY if getattr(args, name)]
        if given:
            parser.error(f"--{given[0]} is a Slurm setting; it needs --executor slurm")
    elif not args.partition:
        parser.error("--executor slurm needs --partition")
    if args.executor == "slurm" and args.push_to_hub:
        parser.error("--push_to_hub cannot follow a Slurm submission; push the published dataset afterwards")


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
    _add_executor_arguments(common)
    sub = parser.add_subparsers(dest="converter", required=True)
    for name, source in converter_sources().items():
        source.add_arguments(sub.add_parser(name, parents=[common], help=source.help))
    return parser


def _convert_with_executor(
    args: argparse.Namespace, converter: ConverterSource, read: SourceRead, **plan_kwargs
) -> ConversionSummary | None:
    """Convert on the datatrove executor of ``args``: the local one returns the summary; Slurm submits the jobs,
    prints their ids and returns None (the publish job then runs the source's cleanup)."""
    plan = plan_conversion(read.episodes, args.root, **plan_kwargs)
    if args.executor == "local":
        return distributed.convert_locally(
            plan,
            read.episodes,
            workers=args.workers or 1,
            tasks=args.tasks,
            skip_bad=args.skip_bad,
            overwrite=args.overwrite,
        )
    settings = distributed.SlurmSettings(
        partition=args.partition,
        time=args.time,
        cpus_per_task=args.cpus_per_task,
        mem_per_cpu_gb=args.mem_per_cpu_gb,
        workers=args.workers or -1,
        qos=args.qos,
        job_name=args.job_name,
        env_command=args.env_command,
    )
    logs_dir = (args.logs_dir or distributed.default_logs_dir(plan.root)).absolute()
    conversion, publishing = distributed.slurm_executors(
        plan,
        read.episodes,
        settings,
        tasks=args.tasks,
        skip_bad=args.skip_bad,
        overwrite=args.overwrite,
        logs_dir=logs_dir,
        cleanup=None if converter.cleanup is None else partial(converter.cleanup, args),
    )
    publishing.run()
    print(
        f"submitted Slurm job {conversion.job_id} ({conversion.tasks} conversion tasks) and job {publishing.job_id} "
        f"(merge and publish, after the first succeeds); {plan.root} appears when it ends. Logs: {logs_dir}. "
        "If a task fails, submit the same command again with --resume."
    )
    return None


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``egox-convert``; returns the process exit code."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.push_to_hub and not args.repo_id:
        parser.error("--push_to_hub needs --repo_id USER/NAME")
    _check_executor_arguments(parser, args)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    quiet_library_output()
    image_size = (args.image_size[0], args.image_size[1])
    source = converter_sources()[args.converter]
    submitted = False
    try:
        with output_location(args.root, args.overwrite):
            try:
                read = source.read(args, image_size)
                if not read.episodes:
                    raise EgoXDataError("no source episodes found", file=str(args.src))
                run = {
                    "source": f"{source.name}:{args.src.absolute()}",
                    "settings": read.settings,
                    "repo_id": args.repo_id,
                    "image_size": image_size,
                    "resume": args.resume,
                    "overwrite": args.overwrite,
                    "shard_episodes": args.shard_episodes,
                }
                if args.executor is None:
                    summary = convert(
                        read.episodes, args.root, skip_bad=args.skip_bad, progress=not args.no_progress, **run
                    )
                else:
                    summary = _convert_with_executor(args, source, read, **run)
                    submitted = summary is None
            finally:
                if source.cleanup is not None and not submitted:
                    source.cleanup(args)
    except (EgoXDataError, OSError, ValueError) as err:
        print(f"egox-convert: error: {err}", file=sys.stderr)
        return 1
    if submitted:
        return 0
    print(summary.describe())
    if args.push_to_hub:
        from lerobot_egox.dataset_converters.hub import push_dataset

        push_dataset(args.root, args.repo_id, private=args.private or None)
        print(f"pushed {args.root} to the hub as {args.repo_id}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
