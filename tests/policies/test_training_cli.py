"""MXT+ and MXT through the stock LeRobot CLIs: lerobot-train from scratch, checkpoint, from_pretrained, finetune
with --policy.path on another dataset, and lerobot-eval in the EgoX MuJoCo env."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from mxt_testing import dataset_meta

from lerobot_egox import layout
from lerobot_egox.statistics import valid_stats

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
STEP_LINE = re.compile(r"step:(\d+) .*? loss:([0-9.]+).*")


def lerobot_train(out: Path, root: Path, repo_id: str, *args: str, steps: int = 3) -> str:
    cmd = [
        str(BIN / "lerobot-train"),
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        f"--steps={steps}",
        "--batch_size=4",
        "--num_workers=0",
        f"--save_freq={steps}",
        "--log_freq=1",
        "--wandb.enable=false",
        f"--output_dir={out}",
        *args,
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=ENV)
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-4000:]
    return log


def step_lines(log: str) -> list[str]:
    return [m.group(0) for m in STEP_LINE.finditer(log)]


def metric(line: str, name: str) -> float | None:
    match = re.search(rf"\b{name}:([0-9.]+)", line)
    return float(match.group(1)) if match else None


@pytest.fixture(scope="module")
def pretrained(two_embodiment_dataset, tmp_path_factory) -> dict[str, tuple[Path, str]]:
    """Both policy types trained for 3 steps by the stock lerobot-train: type -> (pretrained_model dir, log)."""
    out = {}
    for policy_type in ("mxt_plus", "mxt"):
        run = tmp_path_factory.mktemp("train") / policy_type
        log = lerobot_train(run, two_embodiment_dataset, "local/xarm7_g1", f"--policy.type={policy_type}")
        out[policy_type] = (run / "checkpoints" / "last" / "pretrained_model", log)
    return out


@pytest.mark.xdist_group("lerobot_cli")
def test_lerobot_train_logs_action_and_dream_losses_separately(pretrained):
    for policy_type, has_dream in (("mxt_plus", True), ("mxt", False)):
        lines = step_lines(pretrained[policy_type][1])
        assert len(lines) == 3, pretrained[policy_type][1][-3000:]
        for line in lines:
            action, dream, total = metric(line, "action_loss"), metric(line, "dream_loss"), metric(line, "loss")
            assert action is not None and np.isfinite(action) and action > 0
            assert (dream is not None) == has_dream, line
            if has_dream:
                assert dream > 0 and total == pytest.approx(action + 0.5 * dream, abs=2e-3)


@pytest.mark.xdist_group("lerobot_cli")
@pytest.mark.parametrize("policy_type", ["mxt_plus", "mxt"])
def test_checkpoint_loads_in_plain_python_and_acts(pretrained, two_embodiment_dataset, policy_type):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_egox.policies import MXTPlusPolicy, MXTPolicy

    model_dir = pretrained[policy_type][0]
    policy_cls = MXTPlusPolicy if policy_type == "mxt_plus" else MXTPolicy
    policy = policy_cls.from_pretrained(model_dir)
    assert type(policy) is policy_cls and policy.config.embodiments == ["g1", "xarm7"]
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(model_dir))
    item = LeRobotDataset("local/xarm7_g1", root=two_embodiment_dataset)[0]
    batch = {k: v.unsqueeze(0) for k, v in item.items() if isinstance(v, torch.Tensor) and k.startswith("observation.")}
    batch[layout.EMBODIMENT_ID_KEY] = batch[layout.EMBODIMENT_ID_KEY].reshape(1, 1).float()  # as lerobot-eval does
    action = post(policy.select_action(pre(batch)))
    assert action.shape == (1, layout.ACTION.size) and torch.isfinite(action).all()
    spec_mask = torch.as_tensor(policy.specs["xarm7"].action_mask)
    assert torch.all(action[0][spec_mask == 0] == 0) and torch.any(action[0][spec_mask == 1] != 0)


@pytest.mark.xdist_group("lerobot_cli")
def test_finetune_with_policy_path_on_a_new_embodiment(pretrained, z1_xarm7_dataset, tmp_path):
    from lerobot_egox.policies import MXTPlusPolicy

    model_dir = pretrained["mxt_plus"][0]
    log = lerobot_train(
        tmp_path / "ft", z1_xarm7_dataset, "local/z1_xarm7", f"--policy.path={model_dir}", "--policy.optimizer_lr=1e-4"
    )
    assert all(metric(line, "dream_loss") is not None for line in step_lines(log))
    before = MXTPlusPolicy.from_pretrained(model_dir)
    after = MXTPlusPolicy.from_pretrained(tmp_path / "ft" / "checkpoints" / "last" / "pretrained_model")
    assert after.config.embodiments == ["g1", "xarm7", "z1"]

    old, new = before.state_dict(), after.state_dict()
    # g1 is not in the target data: its modules are the pretrained ones, untouched.
    for key in (k for k in old if k.startswith("embodiment_modules.g1.")):
        assert torch.equal(new[key], old[key]), key
    # xarm7 and the trunk carry over and were trained a little (3 steps at lr 1e-4), not re-initialised.
    for prefix in ("embodiment_modules.xarm7.action_experts.", "trunk."):
        keys = [k for k in old if k.startswith(prefix)]
        deltas = [(new[k] - old[k]).abs().max().item() for k in keys]
        assert max(deltas) > 0 and max(deltas) < 5e-3, (prefix, max(deltas))
    # The target dataset's statistics are the ones the finetuned policy uses, for the new and the known embodiment.
    stats = dataset_meta(z1_xarm7_dataset, "local/z1_xarm7").stats
    for name in ("z1", "xarm7"):
        for key, prefix in ((layout.STATE_KEY, "state"), (layout.ACTION_KEY, "action")):
            expected = valid_stats(stats, key, name)
            norm = after.embodiment_modules[name].normalizer
            torch.testing.assert_close(getattr(norm, f"{prefix}_mean"), torch.as_tensor(expected["mean"]))
            torch.testing.assert_close(getattr(norm, f"{prefix}_std"), torch.as_tensor(expected["std"]))


@pytest.mark.xdist_group("lerobot_cli")
@pytest.mark.parametrize("policy_type", ["mxt_plus", "mxt"])
def test_lerobot_eval_runs_the_policy_in_the_egox_env(pretrained, tmp_path, policy_type):
    out = tmp_path / "eval"
    cmd = [
        str(BIN / "lerobot-eval"),
        f"--policy.path={pretrained[policy_type][0]}",
        "--policy.device=cpu",
        "--env.type=egox",
        "--env.embodiment=xarm7",
        "--env.task=sort",
        "--env.image_size=[32,32]",
        "--env.episode_length=12",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={out}",
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=ENV)
    assert result.returncode == 0, (result.stdout + result.stderr)[-4000:]
    info = json.loads((out / "eval_info.json").read_text())
    assert len(info["per_task"][0]["metrics"]["successes"]) == 1


@pytest.mark.xdist_group("lerobot_cli")
def test_lerobot_train_masks_the_loss_per_chunk_step_on_an_episode_subset(hand_leaves_dataset, tmp_path):
    """Human data whose action mask changes mid-episode, one episode of two (global frame index 24 onwards): the
    policy gathers each chunk step's mask by the batch's global index and checks it against the loaded frame's."""
    log = lerobot_train(
        tmp_path / "human",
        hand_leaves_dataset,
        "local/hand_leaves",
        "--policy.type=mxt_plus",
        "--dataset.episodes=[1]",
        "--policy.dream_offsets=[4,8]",
    )
    lines = step_lines(log)
    assert len(lines) == 3, log[-3000:]
    assert all(np.isfinite(metric(line, "action_loss")) and metric(line, "dream_loss") > 0 for line in lines)


@pytest.mark.slow
@pytest.mark.xdist_group("lerobot_cli")
def test_lerobot_train_with_the_egoscale_options_saves_a_policy_that_acts(two_embodiment_dataset, tmp_path):
    """``--policy.action_frame=chunk_relative --policy.action_head=flow`` through the stock lerobot-train; the
    checkpoint keeps both options and the chunk-relative statistics, and acts on a lerobot-eval style frame."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_egox.policies import MXTPlusPolicy
    from lerobot_egox.policies.action_frames import chunk_relative_stats

    options = ("--policy.action_frame=chunk_relative", "--policy.action_head=flow", "--policy.flow_steps=3")
    log = lerobot_train(tmp_path / "run", two_embodiment_dataset, "local/xarm7_g1", "--policy.type=mxt_plus", *options)
    assert all(np.isfinite(metric(line, "action_loss")) for line in step_lines(log))
    model_dir = tmp_path / "run" / "checkpoints" / "last" / "pretrained_model"
    policy = MXTPlusPolicy.from_pretrained(model_dir)
    assert (policy.config.action_frame, policy.config.action_head, policy.config.flow_steps) == (
        "chunk_relative",
        "flow",
        3,
    )
    mean, _ = chunk_relative_stats(two_embodiment_dataset, policy.config.chunk_size)["xarm7"]["right_ee_pose"]
    span = layout.ACTION.offsets["right_ee_pose"]
    np.testing.assert_allclose(policy.embodiment_modules["xarm7"].normalizer.action_mean[span].numpy(), mean, atol=1e-6)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(model_dir))
    item = LeRobotDataset("local/xarm7_g1", root=two_embodiment_dataset)[0]
    batch = {k: v.unsqueeze(0) for k, v in item.items() if isinstance(v, torch.Tensor) and k.startswith("observation.")}
    batch[layout.EMBODIMENT_ID_KEY] = batch[layout.EMBODIMENT_ID_KEY].reshape(1, 1).float()  # as lerobot-eval does
    action = post(policy.select_action(pre(batch)))
    assert action.shape == (1, layout.ACTION.size) and torch.isfinite(action).all()
