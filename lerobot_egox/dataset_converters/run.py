"""Running a conversion: streaming, shards, resume, bad-input handling, progress and the atomic final rename.

Every converter turns its input into a sequence of :class:`SourceEpisode` (a stable name and a generator of
``EgoXDatasetWriter.add_frame`` arguments). A conversion is three steps, shared by the single-process
:func:`convert` and the datatrove executors of :mod:`lerobot_egox.dataset_converters.distributed`:

1. :func:`plan_conversion` checks ``root`` (:func:`check_root`: a root under a file or in a read-only folder is
   refused before any work) and lays the episodes out in shards of ``shard_episodes`` in the hidden work
   directory ``.<root name>.convert/`` next to ``root`` (its ``progress.json`` holds the source, the settings and
   the shards). With ``resume=True`` an interrupted run's work directory is kept (the source, settings and shards
   must match); without it a leftover one is discarded and the run restarts.
2. :func:`convert_shard` streams one shard's episodes (one episode's frames at a time: memory does not grow with
   the dataset) into its own complete EgoX dataset in the work directory and records it finished
   (``shard-NNNNN.json``); a finished shard is skipped, so a re-run resumes. Shards are independent of each
   other: any process may convert any of them. An :class:`~lerobot_egox.errors.EgoXDataError` (file, frame,
   field) aborts, or with ``skip_bad=True`` drops that episode, listed in the summary and in ``meta/egox.json``.
3. :func:`publish_conversion` merges the shards in order (LeRobot's aggregation, :mod:`lerobot_egox.merging`) and
   renames the result onto ``root`` only when every shard succeeded, so a failed run leaves nothing under
   ``root``, and the work directory only when it holds finished shards to resume from
   (:func:`discard_unresumable`).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from lerobot_egox import layout
from lerobot_egox.dataset_writer import EgoXDatasetWriter, publish
from lerobot_egox.errors import EgoXDataError
from lerobot_egox.merging import merge_datasets

DEFAULT_SHARD_EPISODES = 50
PROGRESS_EVERY = 100  # frames between progress-bar refreshes inside an episode
MANIFEST = "progress.json"
_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SourceEpisode:
    """One source episode: a ``name`` stable across runs (e.g. its relative path) and its frame generator."""

    name: str
    frames: Callable[[], Iterable[dict]]


@dataclass
class ConversionSummary:
    """What a conversion did."""

    root: Path
    episodes: int = 0
    frames: int = 0
    resumed_episodes: int = 0
    skipped: list[dict] = field(default_factory=list)
    seconds: float = 0.0

    def describe(self) -> str:
        lines = [
            f"wrote {self.episodes} episodes, {self.frames} frames to {self.root} in {self.seconds:.1f} s"
            + (f" ({self.resumed_episodes} episodes from an earlier run)" if self.resumed_episodes else "")
        ]
        if self.skipped:
            lines.append(f"skipped {len(self.skipped)} bad episodes:")
            lines += [f"  {item['episode']}: {item['error']}" for item in self.skipped]
        return "\n".join(lines)


def work_dir(root: Path) -> Path:
    """The hidden directory next to ``root`` that holds an unfinished conversion."""
    return root.parent / f".{root.name}.convert"


def check_root(root: str | Path, overwrite: bool) -> None:
    """Refuse an output ``root`` that cannot be created: it exists (without ``overwrite``) or is a file, or no
    folder can be made in its nearest existing ancestor (a file, or read-only: probed by making and removing one)."""
    root = Path(root).absolute()
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} already exists; choose another --root or pass --overwrite")
    if root.exists() and not root.is_dir():
        raise EgoXDataError("is a file; choose another --root", file=str(root), field="--root")
    folder = root.parent
    while not folder.exists():
        folder = folder.parent
    try:
        Path(tempfile.mkdtemp(prefix=f".{root.name}.probe-", dir=folder)).rmdir()
    except OSError as err:
        raise EgoXDataError(
            f"cannot create a folder in {folder} ({err.strerror}); choose a writable --root",
            file=str(root),
            field="--root",
        ) from None


@contextmanager
def output_location(root: str | Path, overwrite: bool) -> Iterator[Path]:
    """:func:`check_root`, then on failure remove the folders above ``root`` that the run created (when empty)."""
    root = Path(root).absolute()
    check_root(root, overwrite)
    created = [folder for folder in root.parents if not folder.exists()]
    try:
        yield root
    except BaseException:
        for folder in created:  # deepest first
            try:
                folder.rmdir()
            except OSError:
                break
        raise


def _write_json(path: Path, content: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(content, indent=2))
    os.replace(tmp, path)


@dataclass(frozen=True)
class ConversionPlan:
    """A conversion laid out in its work directory: which source episodes go into which shard.

    Shard ``k`` holds the episodes ``shards[k]`` (in source order) and is written to :meth:`shard_dir` by
    :func:`convert_shard`, independently of every other shard, so shards can be converted in any order, by any
    number of processes; :func:`publish_conversion` merges them in shard order.
    """

    root: Path
    work: Path
    repo_id: str
    source: str
    settings: dict
    image_size: tuple[int, int]
    shards: list[list[str]]

    def shard_dir(self, index: int) -> Path:
        return self.work / f"shard-{index:05d}"

    def shard_record(self, index: int) -> Path:
        """The file that marks shard ``index`` finished: its written and skipped episodes and frame count."""
        return self.work / f"shard-{index:05d}.json"

    def finished(self) -> dict[int, dict]:
        """The records of the finished shards by index."""
        return {
            k: json.loads(self.shard_record(k).read_text())
            for k in range(len(self.shards))
            if self.shard_record(k).exists()
        }


def shard_plan(names: Sequence[str], shard_episodes: int) -> list[list[str]]:
    """``names`` cut into consecutive shards of ``shard_episodes`` (the last one shorter)."""
    if shard_episodes < 1:
        raise ValueError(f"shard_episodes must be at least 1, got {shard_episodes}")
    return [list(names[first : first + shard_episodes]) for first in range(0, len(names), shard_episodes)]


def plan_conversion(
    episodes: Sequence[SourceEpisode],
    root: str | Path,
    *,
    source: str,
    settings: dict,
    repo_id: str | None = None,
    image_size: tuple[int, int] = layout.DEFAULT_IMAGE_SIZE,
    resume: bool = False,
    overwrite: bool = False,
    shard_episodes: int = DEFAULT_SHARD_EPISODES,
) -> ConversionPlan:
    """Check ``root`` and open its work directory: resumed (the source, settings and shards must match the
    interrupted run's; its unfinished shards are redone) or started fresh (a leftover one is discarded)."""
    root = Path(root).absolute()
    check_root(root, overwrite)
    names = [episode.name for episode in episodes]
    if len(set(names)) != len(names):
        raise ValueError("source episode names must be unique")
    repo_id = repo_id or f"local/{root.name}"
    plan = ConversionPlan(
        root=root,
        work=work_dir(root),
        repo_id=repo_id,
        source=source,
        settings=json.loads(json.dumps(settings)),
        image_size=(int(image_size[0]), int(image_size[1])),
        shards=shard_plan(names, shard_episodes),
    )
    run_key = {"source": source, "settings": plan.settings, "image_size": list(plan.image_size), "repo_id": repo_id}
    path = plan.work / MANIFEST
    if resume and path.exists():
        manifest = json.loads(path.read_text())
        if manifest.get("run") != run_key:
            raise ValueError(
                f"cannot resume {plan.work}: it was started with different source or settings "
                f"({manifest.get('run')} vs {run_key}); run without --resume to start over"
            )
        if manifest.get("shards") != plan.shards:
            raise ValueError(
                f"cannot resume {plan.work}: the source's episodes or --shard_episodes differ from the interrupted "
                "run's; run without --resume to start over"
            )
        return plan
    if plan.work.exists():
        shutil.rmtree(plan.work)
    plan.work.mkdir(parents=True)
    _write_json(path, {"run": run_key, "shards": plan.shards})
    return plan


def _convert_episode(writer: EgoXDatasetWriter, episode: SourceEpisode, on_frames: Callable[[int], None]) -> int:
    """Write one episode; returns its frame count. EgoXDataErrors are re-raised naming the source episode.
    ``on_frames`` is called with the episode's frame count every :data:`PROGRESS_EVERY` frames."""
    count = 0
    try:
        for frame in episode.frames():
            writer.add_frame(**frame)
            count += 1
            if count % PROGRESS_EVERY == 0:
                on_frames(count)
        if count == 0:
            raise EgoXDataError("no frames", file=episode.name)
        writer.save_episode()
    except EgoXDataError as err:
        writer.discard_episode()
        if err.file is None:
            raise EgoXDataError(
                err.reason, file=episode.name, frame=err.frame, field=err.field, episode=err.episode
            ) from err
        raise
    return count


class EpisodeProgress:
    """One tqdm bar over a plan's episodes, showing the frames written and the episodes skipped."""

    def __init__(self, plan: ConversionPlan, enabled: bool) -> None:
        finished = plan.finished().values()
        self.frames = sum(record["frames"] for record in finished)
        self.skipped = sum(len(record["skipped"]) for record in finished)
        done = sum(len(record["episodes"]) + len(record["skipped"]) for record in finished)
        total = sum(len(shard) for shard in plan.shards)
        self.bar = tqdm(total=total, initial=done, unit="episode", disable=not enabled)

    def episode_frames(self, count: int) -> None:
        self.bar.set_postfix(frames=self.frames + count)

    def episode_done(self, frames: int, skipped: bool) -> None:
        self.frames += frames
        self.skipped += skipped
        self.bar.update(1)
        self.bar.set_postfix(frames=self.frames, skipped=self.skipped)


def convert_shard(
    plan: ConversionPlan,
    index: int,
    episodes: Mapping[str, SourceEpisode],
    *,
    skip_bad: bool = False,
    progress: EpisodeProgress | None = None,
) -> dict:
    """Convert shard ``index`` of ``plan`` into its own complete EgoX dataset in the work directory and record it
    finished; a shard finished earlier is kept as it is. Returns the shard's record."""
    record_path = plan.shard_record(index)
    if record_path.exists():
        return json.loads(record_path.read_text())
    target = plan.shard_dir(index)
    for leftover in [target, *plan.work.glob(f".{target.name}.partial-*")]:  # of an interrupted attempt
        if leftover.exists():
            shutil.rmtree(leftover)
    writer = EgoXDatasetWriter(
        target, plan.repo_id, image_size=plan.image_size, source=plan.source, settings=plan.settings
    )
    on_frames = progress.episode_frames if progress is not None else lambda _count: None
    record = {"episodes": [], "frames": 0, "skipped": []}
    try:
        for name in plan.shards[index]:
            frames = 0
            try:
                frames = _convert_episode(writer, episodes[name], on_frames)
                record["episodes"].append(name)
                record["frames"] += frames
            except EgoXDataError as err:
                if not skip_bad:
                    raise
                _log.warning("skipping %s: %s", name, err)
                record["skipped"].append({"episode": name, "error": str(err)})
            if progress is not None:
                progress.episode_done(frames, skipped=frames == 0)
        if record["episodes"]:
            writer.finalize()
        else:
            writer.abort()
    except BaseException:
        writer.abort()
        raise
    _write_json(record_path, record)
    return record


def discard_unresumable(plan: ConversionPlan) -> None:
    """After a failed run: remove the work directory when it holds no finished shard to resume from."""
    if not plan.finished():
        shutil.rmtree(plan.work, ignore_errors=True)


def _assemble(plan: ConversionPlan, records: list[dict]) -> Path:
    """One complete dataset directory inside the work directory holding every written shard in shard order, its
    ``meta/egox.json`` naming the source once, with the skipped episodes."""
    shards = [plan.shard_dir(k) for k, record in enumerate(records) if record["episodes"]]
    merged = plan.work / "merged"
    shutil.rmtree(merged, ignore_errors=True)  # left by an interrupted publish
    target = shards[0] if len(shards) == 1 else merge_datasets(shards, merged, plan.repo_id)
    meta = json.loads((target / layout.EGOX_META_FILE).read_text())
    source = meta["sources"][0]
    skipped = [item["episode"] for record in records for item in record["skipped"]]
    meta["sources"] = [{**source, "settings": {**source["settings"], "skipped_episodes": skipped}}]
    _write_json(target / layout.EGOX_META_FILE, meta)
    return target


def publish_conversion(plan: ConversionPlan, overwrite: bool, resumed_episodes: int = 0) -> ConversionSummary:
    """Merge the finished shards of ``plan`` (LeRobot's aggregation), rename the result onto ``plan.root`` and
    remove the work directory. Every shard must be finished; when none wrote an episode, nothing is published."""
    finished = plan.finished()
    missing = [k for k in range(len(plan.shards)) if k not in finished]
    if missing:
        raise RuntimeError(f"cannot publish {plan.root}: shards {missing} of {plan.work} are not finished")
    records = [finished[k] for k in range(len(plan.shards))]
    summary = ConversionSummary(
        root=plan.root,
        episodes=sum(len(record["episodes"]) for record in records),
        frames=sum(record["frames"] for record in records),
        resumed_episodes=resumed_episodes,
        skipped=[item for record in records for item in record["skipped"]],
    )
    if not summary.episodes:
        shutil.rmtree(plan.work)
        raise EgoXDataError(f"no episode could be converted ({len(summary.skipped)} skipped)", file=str(plan.root))
    publish(_assemble(plan, records), plan.root, overwrite)
    shutil.rmtree(plan.work)
    return summary


def resumed_episodes(plan: ConversionPlan) -> int:
    """The episodes already written by an earlier run of ``plan``."""
    return sum(len(record["episodes"]) for record in plan.finished().values())


def convert(
    episodes: Sequence[SourceEpisode],
    root: str | Path,
    *,
    source: str,
    settings: dict,
    repo_id: str | None = None,
    image_size: tuple[int, int] = layout.DEFAULT_IMAGE_SIZE,
    skip_bad: bool = False,
    resume: bool = False,
    overwrite: bool = False,
    shard_episodes: int = DEFAULT_SHARD_EPISODES,
    progress: bool = True,
) -> ConversionSummary:
    """Convert ``episodes`` into the EgoX dataset ``root`` in this process, shard after shard (see the module
    docstring for the guarantees)."""
    start = time.perf_counter()
    plan = plan_conversion(
        episodes,
        root,
        source=source,
        settings=settings,
        repo_id=repo_id,
        image_size=image_size,
        resume=resume,
        overwrite=overwrite,
        shard_episodes=shard_episodes,
    )
    resumed = resumed_episodes(plan)
    by_name = {episode.name: episode for episode in episodes}
    bar = EpisodeProgress(plan, enabled=progress)
    try:
        for index in range(len(plan.shards)):
            convert_shard(plan, index, by_name, skip_bad=skip_bad, progress=bar)
    except BaseException:
        discard_unresumable(plan)
        raise
    finally:
        bar.bar.close()
    summary = publish_conversion(plan, overwrite, resumed)
    summary.seconds = time.perf_counter() - start
    return summary
