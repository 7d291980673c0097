"""MXT+ trained by the stock lerobot-train in 2 processes (``accelerate launch --multi_gpu --num_processes 2`` on CPU,
gloo): the per-chunk-step action masks are right in each process, the EMA teachers are identical across the
processes, the loss curve has the 1-process run's shape, and the checkpoint loads and runs in lerobot-eval."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_egox import layout

BIN = Path(sys.executable).parent
PROBE = Path(__file__).parent / "distributed_probe.py"
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
STEPS = 100
BATCH = 8
WINDOW = 10  # steps averaged at each end of a loss curve
STEP_LINE = re.compile(r"step:(\d+) .*?\bloss:([0-9.]+)")


@pytest.fixture(scope="module")
def dataset(hand_leaves_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two short z1 scoop episodes collected by egox-collect merged with human episodes whose right-hand action mask
    changes mid-episode, so the chunk steps' masks differ from the current frame's; 32x32 images."""
    from lerobot_egox.merging import merge_datasets

    tmp = tmp_path_factory.mktemp("distributed")
    collected = tmp / "z1_scoop"
    collect = [BIN / "egox-collect", "--embodiment", "z1", "--task", "scoop", "--episodes", "2", "--root", collected]
    collect += ["--image_size", "32", "32", "--max_steps", "40", "--keep_failed"]
    result = subprocess.run(collect, capture_output=True, text=True, timeout=600, env=ENV)
    assert result.returncode == 0, (result.stdout + result.stderr)[-4000:]
    return merge_datasets([collected, hand_leaves_dataset], tmp / "z1_human")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def train(dataset: Path, out: Path, processes: int, *flags: str) -> tuple[str, dict[int, dict]]:
    """lerobot-train through the probe in ``processes`` processes; its log and each process's record by rank."""
    launcher = [BIN / "accelerate", "launch", "--multi_gpu", "--num_processes", str(processes), "--num_machines", "1"]
    launcher += ["--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", str(free_port())]
    record = out.parent / f"{out.name}_record"
    record.mkdir()
    cmd = [*(launcher if processes > 1 else [sys.executable]), str(PROBE), str(record)]
    cmd += [f"--dataset.repo_id=local/{dataset.name}", f"--dataset.root={dataset}", "--policy.type=mxt_plus"]
    cmd += ["--policy.device=cpu", "--policy.push_to_hub=false", "--policy.dream_offsets=[4,8]", "--seed=3"]
    cmd += [f"--steps={STEPS}", f"--batch_size={BATCH}", "--num_workers=0", f"--save_freq={STEPS}", "--log_freq=1"]
    cmd += ["--wandb.enable=false", f"--output_dir={out}", *flags]
    result = subprocess.run([str(part) for part in cmd], capture_output=True, text=True, timeout=900, env=ENV)
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-4000:]
    return log, {int(p.stem[4:]): torch.load(p) for p in record.glob("rank*.pt")}


def losses(log: str) -> np.ndarray:
    steps = {int(step): float(loss) for step, loss in STEP_LINE.findall(log)}
    assert sorted(steps) == list(range(1, STEPS + 1)), log[-3000:]
    return np.array([steps[s] for s in range(1, STEPS + 1)])


def expected_target_valid(dataset: Path, index: torch.Tensor, is_pad: torch.Tensor) -> torch.Tensor:
    """The validity of each chunk step's target, from the frames' stored action masks: frame ``index + s``'s mask,
    nothing at padded steps."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    frames = LeRobotDataset(f"local/{dataset.name}", root=dataset).hf_dataset.with_format("numpy")
    masks = np.zeros((len(frames), layout.ACTION.size), dtype=bool)
    masks[frames["index"]] = np.stack(frames[layout.ACTION_MASK_KEY]) > 0
    steps = index[:, None] + torch.arange(is_pad.shape[1])
    gathered = torch.from_numpy(masks[steps.clamp(max=len(masks) - 1).numpy()])
    return gathered & ~is_pad[..., None]


@pytest.fixture(scope="module")
def runs(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[int, tuple[Path, str, dict[int, dict]]]:
    """processes -> (output dir, log, records by rank) of the 1- and 2-process runs."""
    tmp = tmp_path_factory.mktemp("train")
    return {
        processes: (tmp / f"p{processes}", *train(dataset, tmp / f"p{processes}", processes)) for processes in (1, 2)
    }


@pytest.mark.slow
def test_two_processes_train_as_one_with_identical_teachers_and_right_masks(dataset: Path, runs):
    out, log, records = runs[2]
    assert f"Effective batch size: {BATCH} x 2 = {2 * BATCH}" in log
    assert sorted(records) == [0, 1] and all(record["steps"] == STEPS for record in records.values())

    # (1) Per-chunk-step masks, gathered by global frame index, right in each process, on batches of its own.
    seen = {}
    for rank, record in records.items():
        index, is_pad, valid = (torch.cat(record[key]) for key in ("index", "action_is_pad", "target_valid"))
        assert len(index) == STEPS * BATCH
        assert torch.equal(valid, expected_target_valid(dataset, index, is_pad)), f"rank {rank}"
        unpadded = ~is_pad
        assert bool(((valid != valid[:, :1]).any(-1) & unpadded).any()), "the masks never change within a chunk"
        seen[rank] = index.view(STEPS, BATCH)
    assert all(set(seen[0][s].tolist()).isdisjoint(seen[1][s].tolist()) for s in range(STEPS))

    # (2) EMA teachers: each process updates its own copy from the synchronised students; they stay identical, they
    # moved, and the checkpoint (saved by the main process) holds them.
    from lerobot_egox.policies import MXTPlusPolicy

    teachers = [records[rank]["teachers"] for rank in (0, 1)]
    assert teachers[0].keys() == teachers[1].keys()
    for key in teachers[0]:
        assert torch.equal(teachers[0][key], teachers[1][key]), key
    policy = MXTPlusPolicy.from_pretrained(out / "checkpoints" / "last" / "pretrained_model")
    saved = policy.teachers.state_dict()
    assert all(torch.equal(saved[key], value) for key, value in teachers[0].items())
    students = {name: policy.embodiment_modules[name].teacher_modules().state_dict() for name in policy.teachers}
    assert any(
        not torch.equal(value, students[key.split(".")[0]][key.split(".", 1)[1]]) for key, value in saved.items()
    ), "the teachers equal the students: the EMA did not lag"

    # (3) The loss curve has the 1-process run's shape: both fall, and end within a factor of 2 of each other.
    one, two = losses(runs[1][1]), losses(log)
    for curve in (one, two):
        assert curve[-WINDOW:].mean() < 0.8 * curve[:WINDOW].mean(), curve
    assert 0.5 < two[-WINDOW:].mean() / one[-WINDOW:].mean() < 2.0, (one, two)


@pytest.mark.slow
def test_the_two_process_checkpoint_runs_in_lerobot_eval(runs, tmp_path: Path):
    model = runs[2][0] / "checkpoints" / "last" / "pretrained_model"
    out = tmp_path / "eval"
    cmd = [BIN / "lerobot-eval", f"--policy.path={model}", "--policy.device=cpu", "--env.type=egox"]
    cmd += ["--env.embodiment=z1", "--env.task=scoop", "--env.image_size=[32,32]", "--env.episode_length=12"]
    cmd += ["--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={out}"]
    result = subprocess.run([str(part) for part in cmd], capture_output=True, text=True, timeout=600, env=ENV)
    assert result.returncode == 0, (result.stdout + result.stderr)[-4000:]
    info = json.loads((out / "eval_info.json").read_text())
    assert len(info["per_task"][0]["metrics"]["successes"]) == 1
