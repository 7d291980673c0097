"""A joint-space robot recording written with plain ``LeRobotDataset.create`` and a test MJCF arm (Z1-like axes).

``hand_fk`` is the arm's forward kinematics written out by hand, independent of MuJoCo.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute

from lerobot_egox import geometry

SOURCE_NAMES = ["waist", "shoulder", "elbow", "wrist_pitch", "wrist_yaw", "wrist_roll", "gripper"]
CAMERA_POS = np.array([-0.2, 0.0, 0.5])
CAMERA_PITCH = 0.5
LINKS = [(0, 0, 0.1), (0.3, 0, 0), (0.25, 0, 0), (0.07, 0, 0), (0.05, 0, 0)]
AXES = "zyyyzx"
EE_OFFSET = np.array([0.05, 0.0, 0.0])
TOOL_POINTS = np.array([[0.1, 0.0, 0.0], [0.07, 0.02, 0.0], [0.07, -0.02, 0.0]])
ARM_XML = f"""
<mujoco model="test_arm">
  <compiler angle="radian"/>
  <worldbody>
    <camera name="head" pos="{CAMERA_POS[0]} {CAMERA_POS[1]} {CAMERA_POS[2]}"
            xyaxes="0 -1 0 {np.sin(CAMERA_PITCH)} 0 {np.cos(CAMERA_PITCH)}"/>
    <body name="base">
      <joint name="j1" axis="0 0 1"/>
      <geom type="capsule" fromto="0 0 0 0 0 0.1" size="0.03"/>
      <body name="l1" pos="0 0 0.1">
        <joint name="j2" axis="0 1 0"/>
        <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.02"/>
        <body name="l2" pos="0.3 0 0">
          <joint name="j3" axis="0 1 0"/>
          <geom type="capsule" fromto="0 0 0 0.25 0 0" size="0.02"/>
          <body name="l3" pos="0.25 0 0">
            <joint name="j4" axis="0 1 0"/>
            <geom type="sphere" size="0.02"/>
            <body name="l4" pos="0.07 0 0">
              <joint name="j5" axis="0 0 1"/>
              <geom type="sphere" size="0.02"/>
              <body name="l5" pos="0.05 0 0">
                <joint name="j6" axis="1 0 0"/>
                <geom type="box" size="0.02 0.02 0.02"/>
                <site name="ee" pos="{EE_OFFSET[0]} 0 0"/>
                <site name="tool_tip" pos="0.15 0 0"/>
                <site name="tool_left" pos="0.12 0.02 0"/>
                <site name="tool_right" pos="0.12 -0.02 0"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""
MAPPING = {
    "camera": "observation.images.front",
    "model": "arm.xml",
    "fu_frame": "camera:head",
    "robot_joints": {"columns": SOURCE_NAMES[:6], "model_joints": ["j1", "j2", "j3", "j4", "j5", "j6"]},
    "ee": {"right": {"frame": "site:ee", "keypoints": ["site:tool_tip", "site:tool_left", "site:tool_right"]}},
}


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def hand_fk(q: np.ndarray) -> np.ndarray:
    """World-from-EE of the test arm, by hand."""
    transform = np.eye(4)
    offsets = [np.zeros(3), *[np.array(link) for link in LINKS]]
    for axis, angle, offset in zip(AXES, q, offsets, strict=True):
        step = np.eye(4)
        step[:3, :3], step[:3, 3] = _rot(axis, angle), offset
        transform = transform @ step
    return transform @ geometry.se3(np.eye(3), EE_OFFSET)


def joint_trajectory(episode: int, frames: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0, 1, frames)[:, None]
    phase = np.arange(7)[None] * 0.7 + episode
    state = 0.6 * np.sin(2 * np.pi * 0.5 * t + phase)
    state[:, 1] += 0.4  # shoulder up
    action = state + 0.05 * np.cos(2 * np.pi * t + phase)
    return state.astype(np.float32), action.astype(np.float32)


def write_joint_space_dataset(root: Path) -> Path:
    """A LeRobot v3.0 dataset at ``root`` (30 fps, 2 episodes of 40 frames) written with LeRobot's own writer."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    names = {"names": SOURCE_NAMES}
    dataset = LeRobotDataset.create(
        "test/z1_joint_space",
        fps=30,
        root=root,
        robot_type="test_arm",
        features={
            "observation.state": {"dtype": "float32", "shape": (7,), **names},
            "action": {"dtype": "float32", "shape": (7,), **names},
            "observation.images.front": {
                "dtype": "video",
                "shape": (64, 64, 3),
                "names": ["height", "width", "channels"],
            },
        },
        use_videos=True,
    )
    for episode in range(2):
        state, action = joint_trajectory(episode, 40)
        for i in range(40):
            image = np.full((64, 64, 3), 4 * i + 80 * episode, dtype=np.uint8)
            dataset.add_frame(
                {
                    "observation.state": state[i],
                    "action": action[i],
                    "observation.images.front": image,
                    "task": f"scoop litter {episode}",
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return root


def write_v21_copy(v30_root: Path, out: Path) -> Path:
    """The same recording in LeRobot's older v2.1 layout (per-episode parquet and MP4, jsonl metadata)."""
    import av
    import pyarrow.parquet as pq

    table = pq.read_table(sorted((v30_root / "data").rglob("*.parquet")))
    info = json.loads((v30_root / "meta" / "info.json").read_text())
    episodes = sorted(set(table["episode_index"].to_pylist()))
    camera = next(key for key, ft in info["features"].items() if ft["dtype"] == "video")
    h, w = info["features"][camera]["shape"][:2]
    tasks = {0: "scoop litter 0", 1: "scoop litter 1"}
    (out / "meta").mkdir(parents=True)
    ep_lines, stat_lines = [], []
    for episode in episodes:
        rows = table.filter(pa.compute.equal(table["episode_index"], episode))
        path = out / "data" / "chunk-000" / f"episode_{episode:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(rows, path)
        video = out / "videos" / "chunk-000" / camera / f"episode_{episode:06d}.mp4"
        video.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(video), "w") as container:
            stream = container.add_stream("libx264", rate=info["fps"])
            stream.height, stream.width, stream.pix_fmt = h, w, "yuv420p"
            for i in range(rows.num_rows):
                image = np.full((h, w, 3), 4 * i + 80 * episode, dtype=np.uint8)
                for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)
        ep_lines.append({"episode_index": episode, "tasks": [tasks[episode]], "length": rows.num_rows})
        stats = {}
        for key in ("observation.state", "action"):
            values = np.stack(rows[key].to_numpy(zero_copy_only=False))
            stats[key] = {
                "min": values.min(0).tolist(),
                "max": values.max(0).tolist(),
                "mean": values.mean(0).tolist(),
                "std": values.std(0).tolist(),
                "count": [len(values)],
            }
        stat_lines.append({"episode_index": episode, "stats": stats})
    info.update(
        codebase_version="v2.1",
        total_chunks=1,
        total_videos=len(episodes),
        data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        video_path="videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
    )
    for key in ("data_files_size_in_mb", "video_files_size_in_mb"):
        info.pop(key, None)
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    for name, lines in (
        ("episodes.jsonl", ep_lines),
        ("episodes_stats.jsonl", stat_lines),
        ("tasks.jsonl", [{"task_index": i, "task": t} for i, t in tasks.items()]),
    ):
        (out / "meta" / name).write_text("".join(json.dumps(line) + "\n" for line in lines))
    return out
