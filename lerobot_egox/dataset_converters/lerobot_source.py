"""Reading a local LeRobotDataset v3.0 episode by episode: its columns from parquet and camera frames streamed."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from lerobot_egox.dataset_converters.video import iter_frames


class LeRobotSource:
    """A local v3.0 LeRobotDataset opened for conversion: metadata, per-episode columns and camera frames."""

    def __init__(self, root: str | Path, repo_id: str | None = None) -> None:
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        self.root = Path(root)
        self.meta = LeRobotDatasetMetadata(repo_id or f"local/{self.root.name}", root=self.root)
        if self.meta.episodes is None:
            from lerobot.datasets.io_utils import load_episodes

            self.meta.episodes = load_episodes(self.root)
        self.tasks = {int(row.task_index): str(task) for task, row in self.meta.tasks.iterrows()}
        self._table: tuple[tuple[Path, list[str]], object] | None = None

    def columns(self, episode: int, keys: list[str]) -> dict[str, np.ndarray]:
        """The episode's rows of ``keys`` (plus ``task_index``), read from its parquet file (the last file read is
        kept, with only the needed columns)."""
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        path = self.root / self.meta.get_data_file_path(episode)
        columns = sorted({*keys, "task_index", "episode_index", "frame_index"})
        if self._table is None or self._table[0] != (path, columns):
            self._table = ((path, columns), pq.read_table(path, columns=columns, memory_map=True))
        table = self._table[1]
        rows = table.filter(pc.equal(table["episode_index"], episode)).sort_by("frame_index")
        return {key: rows[key].to_numpy(zero_copy_only=False) for key in [*keys, "task_index"]}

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
