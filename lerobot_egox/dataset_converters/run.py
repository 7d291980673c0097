"""Running a conversion: streaming, shards, resume, bad-input handling, progress and the atomic final rename.

Every converter turns its input into a sequence of :class:`SourceEpisode` (a stable name and a generator of
``EgoXDatasetWriter.add_frame`` arguments) and hands it to :func:`convert`, which:

- streams: one episode's frames at a time go through the writer; memory does not grow with the dataset;
- shards: episodes are written ``shard_episodes`` at a time into complete EgoX datasets inside the hidden work
  directory ``.<root name>.convert/`` next to ``root``, recorded in its ``progress.json`` when each shard is done;
- resumes: with ``resume=True`` an interrupted run keeps its finished shards and converts only the rest (the
  source and settings must match); without it a leftover work directory is discarded and the run restarts;
- handles bad input: an :class:`~lerobot_egox.errors.EgoXDataError` (file, frame, field) aborts the run, or with
  ``skip_bad=True`` drops that episode and is listed in the summary and in ``meta/egox.json``;
- publishes atomically: the shards are merged (LeRobot's aggregation, :mod:`lerobot_egox.merging`) and renamed
  onto ``root`` only when everything succeeded, so a failed run leaves nothing under ``root``, and the work
  directory only when it holds finished shards to resume from;
- checks ``root`` first (:func:`check_root`): a root under a file or in a read-only folder is refused before
  any work.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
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


def _open_manifest(work: Path, run_key: dict, resume: bool) -> dict:
    """The progress manifest of ``work``: resumed (and cleaned of unfinished shards) or started fresh."""
    path = work / MANIFEST
    if work.exists() and resume and path.exists():
        manifest = json.loads(path.read_text())
        if manifest["run"] != run_key:
            raise ValueError(
                f"cannot resume {work}: it was started with different source or settings "
                f"({manifest['run']} vs {run_key}); run without --resume to start over"
            )
        finished = {shard["dir"] for shard in manifest["shards"]}
        for entry in work.iterdir():
            if entry.name != MANIFEST and entry.name not in finished:
                shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
        return manifest
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    manifest = {"run": run_key, "next_shard": 0, "shards": [], "skipped": []}
    _write_json(path, manifest)
    return manifest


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


def _assemble(work: Path, manifest: dict, repo_id: str) -> Path:
    """One complete dataset directory inside ``work`` holding every finished shard, its ``meta/egox.json`` naming
    the source once, with the skipped episodes."""
    shards = [work / shard["dir"] for shard in manifest["shards"]]
    target = shards[0] if len(shards) == 1 else merge_datasets(shards, work / "merged", repo_id)
    meta = json.loads((target / layout.EGOX_META_FILE).read_text())
    source = meta["sources"][0]
    skipped = [item["episode"] for item in manifest["skipped"]]
    meta["sources"] = [{**source, "settings": {**source["settings"], "skipped_episodes": skipped}}]
    _write_json(target / layout.EGOX_META_FILE, meta)
    return target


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
    """Convert ``episodes`` into the EgoX dataset ``root`` (see the module docstring for the guarantees)."""
    root = Path(root).absolute()
    check_root(root, overwrite)
    if shard_episodes < 1:
        raise ValueError(f"shard_episodes must be at least 1, got {shard_episodes}")
    repo_id = repo_id or f"local/{root.name}"
    names = [episode.name for episode in episodes]
    if len(set(names)) != len(names):
        raise ValueError("source episode names must be unique")
    run_key = {"source": source, "settings": settings, "image_size": list(image_size), "repo_id": repo_id}
    work = work_dir(root)
    manifest = _open_manifest(work, json.loads(json.dumps(run_key)), resume)
    done = {name for shard in manifest["shards"] for name in shard["episodes"]}
    done |= {item["episode"] for item in manifest["skipped"]}
    pending = [episode for episode in episodes if episode.name not in done]
    summary = ConversionSummary(root=root, resumed_episodes=sum(len(s["episodes"]) for s in manifest["shards"]))
    start = time.perf_counter()
    bar = tqdm(total=len(episodes), initial=len(episodes) - len(pending), unit="episode", disable=not progress)
    try:
        for first in range(0, len(pending), shard_episodes):
            shard_dir = f"shard-{manifest['next_shard']:05d}"
            manifest["next_shard"] += 1
            writer = EgoXDatasetWriter(
                work / shard_dir, repo_id, image_size=image_size, source=source, settings=settings
            )
            written, skipped, frames = [], [], 0
            try:
                for episode in pending[first : first + shard_episodes]:
                    try:
                        done_frames = frames + sum(s["frames"] for s in manifest["shards"])
                        frames += _convert_episode(
                            writer, episode, lambda n, base=done_frames: bar.set_postfix(frames=base + n)
                        )
                        written.append(episode.name)
                    except EgoXDataError as err:
                        if not skip_bad:
                            raise
                        _log.warning("skipping %s: %s", episode.name, err)
                        skipped.append({"episode": episode.name, "error": str(err)})
                    bar.update(1)
                    total = frames + sum(s["frames"] for s in manifest["shards"])
                    bar.set_postfix(frames=total, skipped=len(manifest["skipped"]) + len(skipped))
                if written:
                    writer.finalize()
                else:
                    writer.abort()
            except BaseException:
                writer.abort()
                raise
            if written:
                manifest["shards"].append({"dir": shard_dir, "episodes": written, "frames": frames})
            manifest["skipped"] += skipped
            _write_json(work / MANIFEST, manifest)
    except BaseException:
        if not manifest["shards"] and not manifest["skipped"]:  # nothing to resume from
            shutil.rmtree(work, ignore_errors=True)
        raise
    finally:
        bar.close()
    summary.skipped = list(manifest["skipped"])
    if not manifest["shards"]:
        shutil.rmtree(work)
        raise EgoXDataError(f"no episode could be converted ({len(summary.skipped)} skipped)", file=str(root))
    publish(_assemble(work, manifest, repo_id), root, overwrite)
    shutil.rmtree(work)
    summary.episodes = sum(len(s["episodes"]) for s in manifest["shards"])
    summary.frames = sum(s["frames"] for s in manifest["shards"])
    summary.seconds = time.perf_counter() - start
    return summary
