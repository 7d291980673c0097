"""Conversion speed and peak memory of the EgoDex (human) and LeRobot (robot) converters.

Generates a human recording in the EgoDex layout (30 Hz HDF5 poses + H.264 MP4) of ``--minutes`` minutes and a
joint-space xArm7 LeRobotDataset (30 fps, the example mapping on the simulated model), then converts each in a
fresh process and prints EgoX frames/s, source frames/s, the CPU time used (a figure that holds up better than wall
time on a shared machine) and the peak resident memory of that process (with the memory right after imports, to
separate the fixed cost of torch/LeRobot from the conversion's own).

    python benchmarks/bench_converters.py --minutes 10 --also_minutes 1
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

MAPPING = Path(__file__).parents[1] / "lerobot_egox" / "dataset_converters" / "mappings" / "xarm7.json"


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def write_human_recording(directory: Path, minutes: float, video_hw: tuple[int, int]) -> Path:
    """One EgoDex-layout episode: a head camera turning slowly, two hands moving in front of it."""
    import av
    import h5py

    from lerobot_egox import geometry

    n = int(minutes * 60 * 30)
    t = np.arange(n) / 30.0
    yaw = 0.3 * np.sin(0.2 * t)
    # ARKit world (y up); OpenCV camera axes: x right, y down, z forward (initially looking along world -z).
    c, s = np.cos(yaw), np.sin(yaw)
    forward = np.stack([-s, np.zeros(n), -c], -1)
    right = np.stack([c, np.zeros(n), -s], -1)
    down = np.cross(forward, right)
    camera = geometry.se3(np.stack([right, down, forward], -1), np.stack([0.1 * t % 1, 1.6 + 0 * t, 0 * t], -1))
    arrays = {"transforms/camera": camera, "camera/intrinsic": np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])}
    tips = {"Thumb": (0.03, 0.04), "IndexFinger": (0.09, 0.02), "MiddleFinger": (0.1, 0.0)}
    tips |= {"RingFinger": (0.09, -0.02), "LittleFinger": (0.07, -0.04)}
    for side, y in (("left", 0.12), ("right", -0.12)):
        local = np.stack([0.4 + 0.05 * np.sin(t + y), y + 0 * t, -0.2 + 0.05 * np.cos(0.7 * t)], -1)
        wrist = camera.copy()
        wrist[:, :3, 3] = camera[:, :3, 3] + local[:, :1] * forward - local[:, 1:2] * right - local[:, 2:3] * down
        arrays[f"transforms/{side}Hand"] = wrist
        arrays[f"confidences/{side}Hand"] = np.full(n, 0.9)
        for finger, (dx, dy) in tips.items():
            joint = wrist.copy()
            joint[:, :3, 3] = geometry.transform_points(wrist, np.array([[dx, dy, 0.0]]))[:, 0]
            arrays[f"transforms/{side}{finger}Tip"] = joint
            arrays[f"confidences/{side}{finger}Tip"] = np.full(n, 0.9)
    path = directory / "benchmark_task" / "0.hdf5"
    path.parent.mkdir(parents=True)
    with h5py.File(path, "w") as f:
        for name, value in arrays.items():
            f.create_dataset(name, data=value.astype(np.float32))
        f.attrs["llm_description"] = "move both hands in front of the head"
    h, w = video_hw
    yy, xx = np.mgrid[0:h, 0:w]
    patterns = [  # a moving pattern, cycled (generating 18000 distinct frames would dominate the benchmark)
        av.VideoFrame.from_ndarray(
            np.stack([(xx + 8 * i) % 256, (yy + 4 * i) % 256, (xx + yy + 6 * i) % 256], -1).astype(np.uint8), "rgb24"
        )
        for i in range(32)
    ]
    with av.open(str(path.with_suffix(".mp4")), "w") as container:
        stream = container.add_stream("libx264", rate=30, options={"preset": "ultrafast"})
        stream.height, stream.width, stream.pix_fmt = h, w, "yuv420p"
        for i in range(n):
            for packet in stream.encode(patterns[i % len(patterns)]):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return directory


def write_robot_dataset(root: Path, episodes: int, frames: int, camera_hw: tuple[int, int]) -> Path:
    """A joint-space xArm7 + LEAP dataset written by plain LeRobotDataset.create (smooth joint trajectories)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    mapping = json.loads(MAPPING.read_text())
    names = mapping["robot_joints"]["columns"] + mapping["ee_joints"]["columns"]
    vector = {"dtype": "float32", "shape": (len(names),), "names": names}
    camera = {"dtype": "video", "shape": (*camera_hw, 3), "names": ["height", "width", "channels"]}
    features = {"observation.state": vector, "action": dict(vector), mapping["camera"]: camera}
    dataset = LeRobotDataset.create("bench/xarm7_joints", fps=30, features=features, root=root)
    home = np.array([0.0, 0.05, 0.0, 1.05, 0.0, 1.0, 0.0] + [0.2] * 16)
    rng = np.random.default_rng(0)
    for _ in range(episodes):
        phase = rng.uniform(0, 2 * np.pi, len(names))
        for i in range(frames):
            q = (home + 0.3 * np.sin(2 * np.pi * i / frames + phase)).astype(np.float32)
            image = np.full((*camera_hw, 3), i % 256, dtype=np.uint8)
            dataset.add_frame({"observation.state": q, "action": q, mapping["camera"]: image, "task": "sort"})
        dataset.save_episode()
    dataset.finalize()
    return root


def run_conversion(kind: str, src: Path, root: Path, image_size: tuple[int, int]) -> dict:
    """Convert in this process (called in a fresh child) and report frames, time and peak memory."""
    from lerobot_egox.dataset_converters import egodex, lerobot_robot
    from lerobot_egox.dataset_converters.run import convert

    after_imports = _rss_mb()
    start, cpu_start = time.perf_counter(), _cpu_seconds()
    if kind == "human":
        episodes, settings = egodex.source_episodes(src, image_size, 0.5), {}
    else:
        episodes, settings = lerobot_robot.source_episodes(src, "xarm7", MAPPING, image_size, work=root)
    summary = convert(episodes, root, source=kind, settings=settings, image_size=image_size, progress=False)
    seconds = time.perf_counter() - start
    return {
        "egox_frames": summary.frames,
        "seconds": seconds,
        "cpu_seconds": _cpu_seconds() - cpu_start,
        "rss_after_imports_mb": after_imports,
        "peak_rss_mb": _rss_mb(),
    }


def _child(kind: str, src: Path, root: Path, image_size: tuple[int, int]) -> dict:
    cmd = [sys.executable, __file__, "--child", kind, str(src), str(root), str(image_size[0]), str(image_size[1])]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def _report(label: str, source_frames: int, result: dict) -> None:
    fps = result["egox_frames"] / result["seconds"]
    print(
        f"{label}: {source_frames} source frames -> {result['egox_frames']} EgoX frames in {result['seconds']:.1f} s: "
        f"{fps:.0f} EgoX frames/s ({source_frames / result['seconds']:.0f} source frames/s); "
        f"{result['cpu_seconds']:.1f} CPU s ({result['egox_frames'] / result['cpu_seconds']:.0f} frames per CPU s); "
        f"peak RSS {result['peak_rss_mb']:.0f} MB ({result['rss_after_imports_mb']:.0f} MB after imports)",
        flush=True,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="length of the human recording")
    parser.add_argument("--also_minutes", type=float, default=None, help="a second, shorter human recording")
    parser.add_argument("--video_size", type=int, nargs=2, default=[480, 640], metavar=("H", "W"))
    parser.add_argument("--robot_episodes", type=int, default=10)
    parser.add_argument("--robot_frames", type=int, default=300, help="frames per robot episode (30 fps)")
    parser.add_argument("--robot_camera_size", type=int, nargs=2, default=[240, 320], metavar=("H", "W"))
    parser.add_argument("--image_size", type=int, nargs=2, default=[96, 96], metavar=("H", "W"))
    parser.add_argument("--child", nargs=5, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        kind, src, root, h, w = args.child
        print(json.dumps(run_conversion(kind, Path(src), Path(root), (int(h), int(w)))))
        return
    image_size = (args.image_size[0], args.image_size[1])
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for minutes in [m for m in (args.also_minutes, args.minutes) if m]:
            start = time.perf_counter()
            src = write_human_recording(tmp / f"egodex_{minutes}", minutes, tuple(args.video_size))
            print(f"(generated the {minutes:g} min recording in {time.perf_counter() - start:.0f} s)", flush=True)
            result = _child("human", src, tmp / f"human_{minutes}", image_size)
            label = f"human (EgoDex layout, {minutes:g} min, {args.video_size[0]}x{args.video_size[1]} H.264)"
            _report(label, int(minutes * 60 * 30), result)
        start = time.perf_counter()
        src = write_robot_dataset(
            tmp / "robot_src", args.robot_episodes, args.robot_frames, tuple(args.robot_camera_size)
        )
        print(f"(wrote the robot dataset in {time.perf_counter() - start:.0f} s)", flush=True)
        result = _child("robot", src, tmp / "robot", image_size)
        size = f"{args.robot_camera_size[0]}x{args.robot_camera_size[1]}"
        label = f"robot (LeRobot v3.0 xArm7 joint space, {args.robot_episodes} x {args.robot_frames} frames, {size})"
        _report(label, args.robot_episodes * args.robot_frames, result)


if __name__ == "__main__":
    main()
