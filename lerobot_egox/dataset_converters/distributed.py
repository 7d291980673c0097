"""A conversion's shards as the tasks of datatrove's pipeline executors: a local process pool or a Slurm job array.

LeRobot ports its large datasets this way (``examples/port_datasets/slurm_port_shards.py`` and
``slurm_aggregate_shards.py``): a datatrove ``PipelineStep`` converts its share of the source in every task, and a
second job aggregates the shards with LeRobot's ``aggregate_datasets``. Here the two steps are
:class:`ConvertShards` and :class:`PublishShards`, both running the functions of :mod:`.run` on one
:class:`~lerobot_egox.dataset_converters.run.ConversionPlan`, so the result is the single-process conversion's:

- task ``rank`` of ``tasks`` converts the shards ``rank, rank + tasks, ...`` of the plan (one shard per task by
  default), skipping the shards finished earlier, so a re-run with ``--resume`` redoes only what is missing;
- the publish step, one task that runs after every conversion task has succeeded, merges the shards in order
  and renames the result onto ``root`` (nothing is published when a task failed).

Which task finished is recorded by the shards themselves (``shard-NNNNN.json`` in the work directory), not by
datatrove's completion files, so a re-run may use another number of tasks. On the local executor the publish step
runs in the launching process once the pool is done, and datatrove's logs go to ``logs/`` in the work directory;
on Slurm it is a job of its own, and the logs, the pickled executors and Slurm's output files go to ``logs_dir``
(shared by the nodes; by default hidden next to ``root``).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from datatrove.executor import LocalPipelineExecutor
from datatrove.executor.slurm import SlurmPipelineExecutor
from datatrove.pipeline.base import PipelineStep
from datatrove.utils.logging import logger

from lerobot_egox.dataset_converters.run import (
    ConversionPlan,
    ConversionSummary,
    SourceEpisode,
    convert_shard,
    discard_unresumable,
    publish_conversion,
    resumed_episodes,
)
from lerobot_egox.library_output import quiet_library_output

LOCAL_LOGS = "logs"  # datatrove's logs of a local run, inside the work directory
DEFAULT_SLURM_TIME = "04:00:00"  # wall-clock limit of one Slurm task (HH:MM:SS)
DEFAULT_CPUS_PER_TASK = 2  # one for the converter, one for LeRobot's video encoder
DEFAULT_MEM_PER_CPU_GB = 4  # a conversion process: about 0.8 GB of imports (torch, LeRobot, MuJoCo) plus its episode


def task_shards(shards: int, rank: int, tasks: int) -> range:
    """The shards that task ``rank`` of ``tasks`` converts."""
    return range(rank, shards, tasks)


class ConvertShards(PipelineStep):
    """The datatrove step that converts one task's shards of ``plan`` (each into its own EgoX dataset)."""

    name = "EgoX shards"
    type = "Convert"

    def __init__(self, plan: ConversionPlan, episodes: Sequence[SourceEpisode], skip_bad: bool = False) -> None:
        super().__init__()
        self.plan = plan
        self.episodes = list(episodes)
        self.skip_bad = skip_bad

    def run(self, data: None = None, rank: int = 0, world_size: int = 1) -> None:
        quiet_library_output()
        by_name = {episode.name: episode for episode in self.episodes}
        for index in task_shards(len(self.plan.shards), rank, world_size):
            record = convert_shard(self.plan, index, by_name, skip_bad=self.skip_bad)
            self.stat_update("shards")
            self.stat_update("episodes", value=len(record["episodes"]))
            self.stat_update("frames", value=record["frames"])
            self.stat_update("skipped", value=len(record["skipped"]))


class PublishShards(PipelineStep):
    """The datatrove step, run as one task after every :class:`ConvertShards` task, that merges the shards of
    ``plan`` and publishes them onto its root; ``cleanup`` (e.g. a source's temporary copy) runs afterwards."""

    name = "EgoX merge and publish"
    type = "Publish"

    def __init__(self, plan: ConversionPlan, overwrite: bool, cleanup: Callable[[], None] | None = None) -> None:
        super().__init__()
        self.plan = plan
        self.overwrite = overwrite
        self.cleanup = cleanup

    def run(self, data: None = None, rank: int = 0, world_size: int = 1) -> None:
        if rank != 0:
            return
        try:
            summary = publish_conversion(self.plan, self.overwrite)
            logger.info(summary.describe())
        finally:
            if self.cleanup is not None:
                self.cleanup()


@dataclass(frozen=True)
class SlurmSettings:
    """What the Slurm jobs ask for: ``partition``, ``time`` per task, CPUs and memory per task, how many tasks run
    at once (``workers``, -1: no limit), ``qos`` (empty: the cluster's default) and ``env_command``, the shell line
    that makes ``launch_pickled_pipeline`` and this package importable in the job (default: activate this
    process's virtual environment, when it runs in one)."""

    partition: str
    time: str = DEFAULT_SLURM_TIME
    cpus_per_task: int = DEFAULT_CPUS_PER_TASK
    mem_per_cpu_gb: int = DEFAULT_MEM_PER_CPU_GB
    workers: int = -1
    qos: str = ""
    job_name: str | None = None
    env_command: str | None = None


def default_env_command() -> str | None:
    """``source <venv>/bin/activate`` of the virtual environment this process runs in, else None."""
    if sys.prefix == sys.base_prefix:
        return None
    return f"source {Path(sys.prefix) / 'bin' / 'activate'}"


def default_logs_dir(root: Path) -> Path:
    """Where datatrove's logs of a conversion go by default: hidden, next to ``root``."""
    return root.parent / f".{root.name}.convert-logs"


def _tasks(plan: ConversionPlan, tasks: int | None) -> int:
    """The number of conversion tasks: ``tasks`` (at most one per shard), by default one per shard."""
    if tasks is not None and tasks < 1:
        raise ValueError(f"tasks must be at least 1, got {tasks}")
    return min(tasks or len(plan.shards), len(plan.shards))


def local_executor(
    plan: ConversionPlan,
    episodes: Sequence[SourceEpisode],
    *,
    workers: int,
    tasks: int | None = None,
    skip_bad: bool = False,
) -> LocalPipelineExecutor:
    """The executor of the conversion tasks in a pool of ``workers`` processes on this machine; its logs go to
    ``logs/`` in the work directory."""
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    return LocalPipelineExecutor(
        [ConvertShards(plan, episodes, skip_bad)],
        tasks=_tasks(plan, tasks),
        workers=workers,
        logging_dir=str(plan.work / LOCAL_LOGS),
        skip_completed=False,
    )


def convert_locally(
    plan: ConversionPlan,
    episodes: Sequence[SourceEpisode],
    *,
    workers: int,
    tasks: int | None = None,
    skip_bad: bool = False,
    overwrite: bool = False,
) -> ConversionSummary:
    """Convert the shards of ``plan`` with :func:`local_executor`, then merge and publish them in this process
    (:func:`~lerobot_egox.dataset_converters.run.publish_conversion`, as :class:`PublishShards` does). A failed
    task leaves nothing published, and the work directory only when it holds finished shards to resume from."""
    start = time.perf_counter()
    resumed = resumed_episodes(plan)
    try:
        local_executor(plan, episodes, workers=workers, tasks=tasks, skip_bad=skip_bad).run()
    except BaseException:
        discard_unresumable(plan)
        raise
    summary = publish_conversion(plan, overwrite, resumed)
    summary.seconds = time.perf_counter() - start
    return summary


def slurm_executors(
    plan: ConversionPlan,
    episodes: Sequence[SourceEpisode],
    slurm: SlurmSettings,
    *,
    tasks: int | None = None,
    skip_bad: bool = False,
    overwrite: bool = False,
    logs_dir: Path,
    cleanup: Callable[[], None] | None = None,
) -> tuple[SlurmPipelineExecutor, SlurmPipelineExecutor]:
    """The Slurm job array of the conversion tasks and the publish job that runs after it has succeeded
    (``afterok``); ``run()`` the second to submit both with ``sbatch``. ``cleanup`` runs at the end of the publish
    job."""
    job_name = slurm.job_name or f"egox-convert-{plan.root.name}"
    env_command = slurm.env_command if slurm.env_command is not None else default_env_command()
    common = {
        "time": slurm.time,
        "partition": slurm.partition,
        "qos": slurm.qos,
        "env_command": env_command,
        "skip_completed": False,
    }
    conversion = SlurmPipelineExecutor(
        [ConvertShards(plan, episodes, skip_bad)],
        tasks=_tasks(plan, tasks),
        workers=slurm.workers,
        cpus_per_task=slurm.cpus_per_task,
        mem_per_cpu_gb=slurm.mem_per_cpu_gb,
        job_name=job_name,
        logging_dir=str(logs_dir / "convert"),
        **common,
    )
    publishing = SlurmPipelineExecutor(
        [PublishShards(plan, overwrite, cleanup)],
        tasks=1,
        cpus_per_task=slurm.cpus_per_task,
        mem_per_cpu_gb=slurm.mem_per_cpu_gb,
        job_name=f"{job_name}-publish",
        logging_dir=str(logs_dir / "publish"),
        depends=conversion,
        **common,
    )
    return conversion, publishing
