"""The hub card of MXT+ / MXT, rendered offline, and a push to the hub and back at the HfApi boundary."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
import torch
from hub_recorder import HubRecorder
from mxt_testing import REPO_ID, build_policy, dataset_meta

import lerobot_egox
from lerobot_egox.envs import EgoXEnvConfig
from lerobot_egox.policies.model_card import policy_model_card

PYPROJECT = Path(__file__).parents[2] / "pyproject.toml"
POLICY_REPO = "someone/mxt_plus_xarm7_g1"


def train_config(policy, root: Path, env=None):
    """The training configuration lerobot-train hands to push_model_to_hub (validated, so its optimizer is set)."""
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id=REPO_ID, root=str(root)),
        policy=policy.config,
        env=env,
        steps=123,
        batch_size=4,
        seed=5,
        output_dir=root.parent / "unused_train_output",
    )
    cfg.validate()
    return cfg


@pytest.fixture(scope="module")
def policy(two_embodiment_dataset):
    """MXT+ on xarm7 and g1, to be pushed as ``POLICY_REPO``."""
    policy = build_policy(two_embodiment_dataset)
    policy.config.push_to_hub, policy.config.repo_id = True, POLICY_REPO
    return policy


def render(policy, root: Path, env=None) -> str:
    cfg = train_config(policy, root, env)
    card = policy_model_card(policy, REPO_ID, None, ["mine"], cfg=cfg, dataset_meta=dataset_meta(root))
    return str(card)


def test_the_install_line_is_the_distribution_pip_installs():
    assert tomllib.loads(PYPROJECT.read_text())["project"]["name"] == lerobot_egox.DISTRIBUTION


def test_card_says_how_to_install_evaluate_and_finetune(policy, two_embodiment_dataset):
    card = render(policy, two_embodiment_dataset)
    assert "pip install lerobot_policy_egox" in card
    assert f"lerobot-eval --policy.path={POLICY_REPO} --policy.device=cpu" in card
    assert "--env.type=egox --env.embodiment=g1 --env.task=sort --env.variant=id" in card
    assert "egox-report outputs/eval_g1_sort_id" in card
    assert f"lerobot-train --policy.path={POLICY_REPO}" in card
    assert "lerobot-rollout" not in card and "--robot.type=" not in card
    assert "# MXT+ policy for EgoX (g1, xarm7)" in card


def test_card_names_embodiments_statistics_dataset_and_metrics(policy, two_embodiment_dataset):
    card = render(policy, two_embodiment_dataset)
    assert "| `g1` | 1 | yes | 60 | sort, scoop |" in card
    assert "| `xarm7` | 3 | yes | 60 | sort, scoop |" in card
    assert "`observation.state@<embodiment>`" in card
    assert f"- **Repository:** [{REPO_ID}](https://huggingface.co/datasets/{REPO_ID})" in card
    assert "- **Episodes:** 4, **frames:** 120, **frame rate:** 15 fps" in card
    assert "`pc_success` is the success rate" in card and "`avg_sum_reward` is the mean **task score**" in card
    assert "| training steps | 123 |" in card and "| seed | 5 |" in card and "| optimizer | adamw |" in card
    assert "| dreaming | latent targets at offsets [5, 10] |" in card
    header = card.split("---")[1]
    for line in ("library_name: lerobot", f"datasets: {REPO_ID}", "- mxt_plus", "- egox", "- embodiment:g1", "- mine"):
        assert line in header


def test_an_embodiment_without_statistics_is_marked(policy, two_embodiment_dataset):
    normalizer = policy.embodiment_modules["g1"].normalizer
    normalizer.has_stats.fill_(False)
    try:
        card = render(policy, two_embodiment_dataset)
    finally:
        normalizer.has_stats.fill_(True)
    assert "| `g1` | 1 | no: finetune on a dataset with it first | 60 |" in card


def test_the_training_env_is_the_evaluation_example(policy, two_embodiment_dataset):
    env = EgoXEnvConfig(embodiment="xarm7", task="scoop", variant="ood")
    card = render(policy, two_embodiment_dataset, env=env)
    assert "--env.embodiment=xarm7 --env.task=scoop --env.variant=ood" in card


def test_mxt_card(two_embodiment_dataset):
    mxt = build_policy(two_embodiment_dataset, policy_type="mxt")
    card = str(policy_model_card(mxt, REPO_ID, None, None))
    assert "# MXT policy for EgoX (g1, xarm7)" in card and "without embodiment dreaming" in card
    assert "lerobot-eval --policy.path=<hf_user>/<policy_repo_id>" in card and "| dreaming |" not in card


def test_push_to_the_hub_and_load_back(policy, two_embodiment_dataset, tmp_path, monkeypatch):
    """LeRobot's push_model_to_hub (what lerobot-train calls) uploads weights, configs and the EgoX card; the
    uploaded files load back through from_pretrained as from the hub."""
    import lerobot.configs.policies
    import lerobot.policies.pretrained

    from lerobot_egox.policies.modeling_mxt_plus import MXTPlusPolicy

    hub = HubRecorder(monkeypatch, hub_dir=tmp_path / "hub")
    meta = dataset_meta(two_embodiment_dataset)
    policy.push_model_to_hub(train_config(policy, two_embodiment_dataset), dataset_meta=meta)

    assert hub.call("create_repo") == {"repo_id": POLICY_REPO, "private": None, "exist_ok": True}
    upload = hub.call("upload_folder")
    assert upload["repo_id"] == POLICY_REPO and upload["repo_type"] == "model"
    uploaded = tmp_path / "hub" / POLICY_REPO
    assert {p.name for p in uploaded.iterdir()} == {
        "README.md",
        "config.json",
        "model.safetensors",
        "train_config.json",
    }
    card = (uploaded / "README.md").read_text()
    assert "pip install lerobot_policy_egox" in card and "lerobot-rollout" not in card
    assert hub.call("validate")["card"] == card

    hub.serve_downloads(lerobot.policies.pretrained, lerobot.configs.policies)
    loaded = MXTPlusPolicy.from_pretrained(POLICY_REPO)
    assert loaded.config.embodiments == policy.config.embodiments
    expected = policy.state_dict()
    for name, value in loaded.state_dict().items():
        assert torch.equal(value, expected[name]), name
