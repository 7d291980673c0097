"""The env runs under the stock ``lerobot-eval`` with async workers, driving a stock ACT trained on collected data;
``egox-report`` reads its output."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_egox.scripts.collect import collect
from lerobot_egox.scripts.report import main as report_main

BIN = Path(sys.executable).parent


@pytest.mark.xdist_group("lerobot_cli")
def test_stock_lerobot_eval_with_two_async_envs(tmp_path):
    data = tmp_path / "ds"
    collect(data, "xarm7", "sort", episodes=2, max_steps=10, keep_failed=True, progress=False)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
    train = [
        str(BIN / "lerobot-train"),
        "--dataset.repo_id=local/ds",
        f"--dataset.root={data}",
        "--policy.type=act",
        "--policy.pretrained_backbone_weights=null",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        "--steps=1",
        "--batch_size=2",
        "--num_workers=0",
        "--save_freq=1",
        "--wandb.enable=false",
        f"--output_dir={tmp_path / 'act'}",
    ]
    result = subprocess.run(train, capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert result.returncode == 0, (result.stdout + result.stderr)[-3000:]
    out = tmp_path / "eval"
    evaluate = [
        str(BIN / "lerobot-eval"),
        f"--policy.path={tmp_path / 'act' / 'checkpoints' / 'last' / 'pretrained_model'}",
        "--policy.device=cpu",
        "--env.type=egox",
        "--env.embodiment=xarm7",
        "--env.task=sort",
        "--env.variant=ood",
        "--env.episode_length=5",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
        "--eval.use_async_envs=true",
        f"--output_dir={out}",
    ]
    result = subprocess.run(evaluate, capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-3000:]
    assert "async=True" in log
    info = json.loads((out / "eval_info.json").read_text())
    assert info["per_task"][0]["task_group"] == "xarm7_sort_ood" and list(info["per_group"]) == ["xarm7_sort_ood"]
    metrics = info["per_task"][0]["metrics"]
    assert len(metrics["successes"]) == 2 and not any(metrics["successes"])
    assert len(list((out / "videos" / "xarm7_sort_ood_0").glob("*.mp4"))) == 2
    # egox-report reads what lerobot-eval wrote: the env named by the task group, the score as its own key
    assert report_main([str(out), "--out", str(tmp_path / "report")]) == 0
    (row,) = json.loads((tmp_path / "report" / "report.json").read_text())
    assert (row["embodiment"], row["task"], row["variant"], row["n_episodes"]) == ("xarm7", "sort", "ood", 2)
    assert row["score"] == pytest.approx(info["overall"]["avg_sum_reward"]) and row["success_rate"] == 0.0
