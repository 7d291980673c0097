"""Reading a local LeRobotDataset v3.0 episode by episode: its columns from parquet and camera frames streamed.

Opening checks that the metadata agrees with itself (``total_episodes`` against ``meta/episodes``) and each
episode's rows are checked against its metadata (length, the timestamps against ``fps``, the video segment's
duration), so a wrong ``meta/info.json`` is refused instead of believed.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from lerobot_egox.dataset_converters.video import iter_frames
from lerobot_egox.errors import EgoXDataError

INFO_FILE = "meta/info.json"
FRAME_PERIOD_TOLERANCE = 0.1  # relative: the median timestamp step may differ this much from 1 / fps
VIDEO_DURATION_TOLERANCE = 1.5  # frames: a video segment may differ this much from the episode's length


class LeRobotSource:
    """A local v3.0 LeRobotDataset opened for conversion: metadata, per-episode columns and camera frames.

    ``label`` is the dataset the user named (the v2.1 original of a converted copy); errors name it."""

    def __init__(self, root: str | Path, repo_id: str | None = None, label: str | Path | None = None) -> None:
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
        from lerobot.datasets.io_utils import load_episodes

        self.root = Path(root)
        self.label = Path(label or root)
        try:
            self.meta = LeRobotDatasetMetadata(repo_id or f"local/{self.root.name}", root=self.root)
            if self.meta.episodes is None:
                self.meta.episodes = load_episodes(self.root)
            self.tasks = {int(row.task_index): str(task) for task, row in self.meta.tasks.iterrows()}
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise EgoXDataError(f"cannot open as a LeRobotDataset: {err}", file=str(self.label)) from None
        listed = sorted(int(e) for e in self.meta.episodes["episode_index"])
        if listed != list(range(self.meta.total_episodes)):
            raise EgoXDataError(
                f"says {self.meta.total_episodes} episodes but meta/episodes lists {len(listed)} "
                f"(indices {listed[:5]}{'...' if len(listed) > 5 else ''}); correct total_episodes",
                file=str(self.label / INFO_FILE),
                field="total_episodes",
            )
        self._table: tuple[tuple[Path, list[str]], object] | None = None

    def columns(self, episode: int, keys: list[str]) -> dict[str, np.ndarray]:
        """The episode's rows of ``keys`` (plus ``task_index`` and ``timestamp``), read from its parquet file (the
        last file read is kept, with only the needed columns), checked against the episode's metadata."""
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        path = self.root / self.meta.get_data_file_path(episode)
        columns = sorted({*keys, "task_index", "episode_index", "frame_index", "timestamp"})
        if self._table is None or self._table[0] != (path, columns):
            self._table = ((path, columns), pq.read_table(path, columns=columns, memory_map=True))
        table = self._table[1]
        rows = table.filter(pc.equal(table["episode_index"], episode)).sort_by("frame_index")
        out = {key: rows[key].to_numpy(zero_copy_only=False) for key in [*keys, "task_index", "timestamp"]}
        self._check_rows(episode, out["timestamp"])
        return out

    def _check_rows(self, episode: int, timestamps: np.ndarray) -> None:
        length, fps = int(self.meta.episodes[episode]["length"]), float(self.meta.fps)
        if len(timestamps) != length or length == 0:
            raise EgoXDataError(
                f"{len(timestamps)} rows in the data files but meta/episodes says length {length}",
                file=str(self.label),
                episode=episode,
                field="length",
            )
        if length > 1:
            step = float(np.median(np.diff(timestamps.astype(np.float64))))
            if not abs(step * fps - 1.0) <= FRAME_PERIOD_TOLERANCE:
                raise EgoXDataError(
                    f"the timestamps advance {step:.4g} s per frame but fps is {fps:g} (a step of {1 / fps:.4g} s); "
                    "correct fps",
                    file=str(self.label / INFO_FILE),
                    episode=episode,
                    field="fps",
                )

    def check_video_duration(self, episode: int, key: str) -> None:
        """The episode's segment of video ``key`` must last its length at ``fps`` (a wrong fps or a truncated
        video would otherwise repeat or drop frames)."""
        ep, fps = self.meta.episodes[episode], float(self.meta.fps)
        duration = float(ep[f"videos/{key}/to_timestamp"]) - float(ep[f"videos/{key}/from_timestamp"])
        expected = int(ep["length"]) / fps
        if abs(duration - expected) > VIDEO_DURATION_TOLERANCE / fps:
            raise EgoXDataError(
                f"the video segment lasts {duration:.3f} s but {int(ep['length'])} frames at {fps:g} fps last "
                f"{expected:.3f} s; correct fps or the video",
                file=str(self.label / INFO_FILE),
                episode=episode,
                field=key,
            )

    def frames(self, episode: int, key: str, indices: np.ndarray, size: tuple[int, int], rows: dict) -> Iterator:
        """Camera ``key`` images of an episode at frame ``indices``, resized."""
        if self.meta.features[key]["dtype"] == "video":
            ep = self.meta.episodes[episode]
            path = self.root / self.meta.get_video_file_path(episode, key)
            yield from iter_frames(path, indices, size, start_time=float(ep[f"videos/{key}/from_timestamp"]))
            return
        import io

        from PIL import Image

        for i in indices:
            item = rows[key][i]
            data = item["bytes"] if item.get("bytes") else (self.root / item["path"]).read_bytes()
            image = Image.open(io.BytesIO(data)).convert("RGB").resize((size[1], size[0]), Image.Resampling.BOX)
            yield np.asarray(image, dtype=np.uint8)
