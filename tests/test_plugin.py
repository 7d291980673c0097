"""The stock LeRobot CLIs discover the plugin after install, with no extra flags or imports."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent


def cli_help(*args: str) -> str:
    result = subprocess.run([str(BIN / args[0]), *args[1:], "--help"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    return result.stdout


def own_fields(cls, base) -> list[str]:
    inherited = {f.name for f in dataclasses.fields(base)}
    return [f.name for f in dataclasses.fields(cls) if f.name not in inherited and not f.name.startswith("_")]


@pytest.mark.xdist_group("lerobot_cli")
@pytest.mark.parametrize("policy_type", ["mxt_plus", "mxt"])
def test_lerobot_train_lists_policy_fields(policy_type):
    from lerobot.configs.policies import PreTrainedConfig

    import lerobot_egox  # noqa: F401

    config_cls = PreTrainedConfig.get_choice_class(policy_type)
    fields = own_fields(config_cls, PreTrainedConfig)
    assert fields, f"{config_cls.__name__} declares no fields of its own"
    text = cli_help("lerobot-train", f"--policy.type={policy_type}")
    missing = [name for name in fields if f"--policy.{name}" not in text]
    assert not missing, f"lerobot-train --help lacks {missing}"


@pytest.mark.xdist_group("lerobot_cli")
def test_lerobot_eval_lists_env_fields():
    from lerobot.envs.configs import EnvConfig

    import lerobot_egox  # noqa: F401

    config_cls = EnvConfig.get_choice_class("egox")
    fields = own_fields(config_cls, EnvConfig)
    for required in ("embodiment", "task", "variant", "image_size", "episode_length"):
        assert required in [f.name for f in dataclasses.fields(config_cls)]
    text = cli_help("lerobot-eval", "--env.type=egox")
    missing = [name for name in fields if f"--env.{name}" not in text]
    assert not missing, f"lerobot-eval --help lacks {missing}"
