import numpy as np
import pytest

from lerobot_egox.envs.egox_env import EgoXEnv
from lerobot_egox.envs.experts import make_expert
from lerobot_egox.envs.registration import DEFAULT_EPISODE_STEPS, SIMULATED

PAIRS = [(emb, task) for emb, tasks in SIMULATED.items() for task in tasks]


def run_expert(embodiment: str, task: str, variant: str, seed: int) -> dict:
    env = EgoXEnv(embodiment, task, variant, obs_type="agent_pos")
    env.reset(seed=seed)
    expert = make_expert(env, np.random.default_rng(seed))
    info = {}
    for _ in range(DEFAULT_EPISODE_STEPS[task]):
        _, _, terminated, _, info = env.step(expert.act())
        if terminated:
            break
    return info


@pytest.mark.parametrize(("embodiment", "task"), PAIRS)
def test_expert_solves_one_seed(embodiment, task):
    info = run_expert(embodiment, task, "id", seed=1)
    assert info["is_success"] and info["score"] > 0.9


@pytest.mark.slow
@pytest.mark.parametrize(("embodiment", "task"), PAIRS)
def test_expert_success_over_50_seeds(embodiment, task):
    successes = sum(run_expert(embodiment, task, "id", seed)["is_success"] for seed in range(50))
    assert successes >= 45, f"{embodiment}/{task}: {successes}/50"
