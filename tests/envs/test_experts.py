import pytest

from lerobot_egox.envs.egox_env import EgoXEnv
from lerobot_egox.envs.registration import SIMULATED
from lerobot_egox.envs.rollout import final_info

PAIRS = [(emb, task) for emb, tasks in SIMULATED.items() for task in tasks]


def run_expert(embodiment: str, task: str, variant: str, seed: int) -> dict:
    return final_info(EgoXEnv(embodiment, task, variant, obs_type="agent_pos"), seed)


@pytest.mark.parametrize(("embodiment", "task"), PAIRS)
def test_expert_solves_one_seed(embodiment, task):
    info = run_expert(embodiment, task, "id", seed=1)
    assert info["is_success"] and info["score"] > 0.9


@pytest.mark.slow
@pytest.mark.parametrize(("embodiment", "task"), PAIRS)
def test_expert_success_over_50_seeds(embodiment, task):
    successes = sum(run_expert(embodiment, task, "id", seed)["is_success"] for seed in range(50))
    assert successes >= 45, f"{embodiment}/{task}: {successes}/50"
