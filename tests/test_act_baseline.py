"""Stock ACT trains on an EgoX dataset through the stock lerobot-train, with no change to LeRobot."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_egox import layout


@pytest.mark.xdist_group("lerobot_cli")
def test_stock_act_trains_on_egox(two_embodiment_dataset, tmp_path):
    out = tmp_path / "act"
    cmd = [
        str(Path(sys.executable).parent / "lerobot-train"),
        "--dataset.repo_id=local/xarm7_g1",
        f"--dataset.root={two_embodiment_dataset}",
        "--policy.type=act",
        "--policy.pretrained_backbone_weights=null",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        "--steps=2",
        "--batch_size=2",
        "--num_workers=0",
        "--save_freq=2",
        "--log_freq=1",
        "--wandb.enable=false",
        f"--output_dir={out}",
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-3000:]
    losses = [float(x) for x in re.findall(r"step:\d+ .*? loss:([0-9.]+)", log)]
    assert len(losses) == 2 and all(np.isfinite(losses))

    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    model_dir = out / "checkpoints" / "last" / "pretrained_model"
    policy = ACTPolicy.from_pretrained(model_dir).eval()
    assert policy.config.output_features[layout.ACTION_KEY].shape == (layout.ACTION.size,)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(model_dir))
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    item = LeRobotDataset("local/xarm7_g1", root=two_embodiment_dataset)[0]
    batch = {k: v.unsqueeze(0) for k, v in item.items() if isinstance(v, torch.Tensor) and k.startswith("observation.")}
    with torch.no_grad():
        action = post(policy.select_action(pre(batch)))
    assert action.shape == (1, layout.ACTION.size) and torch.isfinite(action).all()
