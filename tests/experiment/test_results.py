import dataclasses
import json

import pytest

from lerobot_egox.experiment.plans import EVAL_SEED
from lerobot_egox.experiment.results import (
    collect_rows,
    episode_metrics,
    eval_summary,
    markdown_table,
    mean_interval,
    means_table,
    pooled_means,
    result_row,
    summarize,
    wilson_interval,
)
from lerobot_egox.experiment.stages import Stage


def test_wilson_interval_matches_the_textbook_values():
    # Wilson 95% interval of 3/10 (Newcombe 1998, method 3): 0.1078-0.6032
    low, high = wilson_interval(3, 10)
    assert low == pytest.approx(0.1078, abs=1e-4) and high == pytest.approx(0.6032, abs=1e-4)
    assert wilson_interval(0, 1) == pytest.approx((0.0, 0.7935), abs=1e-4)


def test_mean_interval_is_cut_to_the_range_the_values_can_take():
    scores = [1.0] * 8 + [0.2, 0.4]
    low, high = mean_interval(scores)
    assert high > 1.0
    assert mean_interval(scores, bounds=(0.0, 1.0)) == (pytest.approx(low), 1.0)


def test_mean_interval_needs_two_values():
    assert mean_interval([0.5]) is None
    low, high = mean_interval([0.0, 1.0])
    assert low < 0.5 < high


def write_info(path, successes, rewards):
    metrics = {"successes": successes, "sum_rewards": rewards, "max_rewards": rewards, "video_paths": []}
    path.write_text(json.dumps({"per_task": [{"task_group": "egox", "task_id": 0, "metrics": metrics}]}))
    return path


def test_episode_metrics_reads_per_episode_values(tmp_path):
    info = write_info(tmp_path / "eval_info.json", [True, False], [1.0, 0.25])
    assert episode_metrics(info) == ([True, False], [1.0, 0.25], [])


def test_a_non_finite_score_is_an_error_naming_file_episode_and_field(tmp_path):
    info = write_info(tmp_path / "eval_info.json", [True, False], [1.0, float("nan")])
    with pytest.raises(ValueError, match=r"eval_info.json: episode 1, field sum_rewards"):
        episode_metrics(info)


def test_an_eval_without_episodes_is_an_error(tmp_path):
    (tmp_path / "eval_info.json").write_text(json.dumps({"per_task": []}))
    with pytest.raises(ValueError, match="re-run that eval stage"):
        episode_metrics(tmp_path / "eval_info.json")


def test_markdown_table_lists_success_interval_and_score():
    row = {
        "embodiment": "z1",
        "task": "scoop",
        "variant": "ood",
        "method": "act",
        "success_rate": 0.3,
        "ci95": [0.1078, 0.6032],
        "score": 0.55,
        "n_episodes": 10,
    }
    assert "| z1 | scoop | ood | act | 30 (11-60) | 0.550 | 10 |" in markdown_table([row])


def write_done_stage(root, stage, finished, **record):
    (root / stage.directory).mkdir(parents=True, exist_ok=True)
    record = {"key": stage.key, "finished": finished, "code": {"commit": stage.kind}, **record}
    (root / stage.directory / "stage.json").write_text(json.dumps(record))


def trained_and_evaluated(root, trained_at, evaluated_at, last_step=3000):
    """A done train stage whose ``checkpoints/last`` points to ``last_step`` and a done eval stage of it."""
    training = Stage(
        "train/act/z1_scoop", "train", ("lerobot-train",), (), "a" * 64, "train/act-a", 1.0, {"steps": 3000}
    )
    evaluation = Stage(
        "eval/act/z1_scoop/id",
        "eval",
        ("lerobot-eval",),
        (training.name,),
        "b" * 64,
        "eval/act-b",
        1.0,
        {"embodiment": "z1", "task": "scoop", "variant": "id", "method": "act"},
    )
    checkpoints = root / training.output / "checkpoints"
    for step in (2000, last_step):
        (checkpoints / f"{step:06d}" / "training_state").mkdir(parents=True, exist_ok=True)
        (checkpoints / f"{step:06d}" / "training_state" / "training_step.json").write_text(json.dumps({"step": step}))
    (checkpoints / "last").symlink_to(f"{last_step:06d}")
    (root / evaluation.output).mkdir(parents=True)
    write_info(root / evaluation.output / "eval_info.json", [True, False], [1.0, 0.5])
    write_done_stage(root, training, trained_at)
    write_done_stage(root, evaluation, evaluated_at)
    return [training, evaluation]


def test_a_row_names_the_checkpoint_and_step_it_evaluated_and_the_code_of_its_stages(tmp_path):
    stages = trained_and_evaluated(tmp_path, "2026-12-16T10:00:00+00:00", "2026-12-16T11:00:00+00:00", last_step=2500)
    (row,) = collect_rows(stages, tmp_path)
    assert row["checkpoint"] == "train/act-a/train/checkpoints/002500/pretrained_model"
    assert row["training_steps"] == 2500  # what LeRobot saved, not the plan's 3000
    assert row["code"] == [{"commit": "eval"}, {"commit": "train"}]
    assert (row["success_rate"], row["score"]) == (0.5, 0.75)


def test_an_evaluation_made_before_its_training_finished_is_refused(tmp_path):
    stages = trained_and_evaluated(tmp_path, "2026-12-16T12:00:00+00:00", "2026-12-16T11:00:00+00:00")
    assert collect_rows(stages, tmp_path) == []  # left out of the report until it is made again
    with pytest.raises(ValueError, match=r"eval/act/z1_scoop/id \(eval/act-b\) was made before train/act/z1_scoop"):
        result_row(stages[1], {s.name: s for s in stages}, tmp_path)


def test_an_evaluation_whose_training_data_was_made_again_is_refused_and_rows_name_every_attempts_code(tmp_path):
    """Staleness reaches past the evaluated training: the data it trained on made again after it."""
    training, evaluation = trained_and_evaluated(tmp_path, "2026-12-16T10:00:00+00:00", "2026-12-16T11:00:00+00:00")
    data = Stage("collect/z1_scoop_2", "collect", ("egox-collect",), (), "c" * 64, "collect/z1-c", 1.0)
    training = dataclasses.replace(training, inputs=(data.name,))
    stages = [data, training, evaluation]
    write_done_stage(tmp_path, data, "2026-12-16T09:00:00+00:00")
    record = tmp_path / training.directory / "stage.json"
    resumed = {**json.loads(record.read_text()), "attempts": [None, {"commit": "before"}, {"commit": "train"}]}
    record.write_text(json.dumps(resumed))
    (row,) = collect_rows(stages, tmp_path)
    assert row["code"] == [{"commit": "eval"}, None, {"commit": "before"}, {"commit": "train"}, {"commit": "collect"}]
    write_done_stage(tmp_path, data, "2026-12-16T10:30:00+00:00")  # made again after the training
    assert collect_rows(stages, tmp_path) == []
    with pytest.raises(ValueError, match=r"\(eval/act-b\) was made before train/act/z1_scoop \(or what it was made"):
        result_row(evaluation, {s.name: s for s in stages}, tmp_path)


def cell(embodiment, task, variant, method, successes, scores):
    return {
        "embodiment": embodiment,
        "task": task,
        "variant": variant,
        "method": method,
        **summarize(successes, scores),
    }


def test_pooled_means_compare_methods_on_the_targets_they_all_have():
    rows = [
        cell("z1", "scoop", "id", "act", [False, False], [0.0, 0.25]),
        cell("z1", "scoop", "id", "mxt", [True, False], [1.0, 0.5]),
        cell("g1", "sort", "id", "act", [True, False, False], [1.0, 0.0, 0.5]),
        cell("g1", "sort", "id", "mxt", [True, True, True], [1.0, 1.0, 1.0]),
        cell("xarm7", "scoop", "id", "mxt", [True], [1.0]),  # act has no xarm7 cell: left out of both means
        cell("z1", "scoop", "ood", "act", [False], [0.0]),
        cell("z1", "scoop", "ood", "mxt", [True], [1.0]),  # one target in ood: no mean there
    ]
    means = pooled_means(rows, ["act", "mxt"], "fig3")
    assert [(m["variant"], m["method"], m["targets"]) for m in means] == [
        ("id", "act", ["g1:sort", "z1:scoop"]),
        ("id", "mxt", ["g1:sort", "z1:scoop"]),
    ]
    act, mxt = means
    assert (act["n_episodes"], act["success_rate"], act["score"]) == (5, 0.2, pytest.approx(0.35))
    assert (mxt["n_episodes"], mxt["success_rate"]) == (5, 0.8)  # pooled episodes, not the mean of the rates
    assert mxt["ci95"] == pytest.approx(wilson_interval(4, 5))
    assert "| fig3 | id | mxt | 80 (38-96) | 0.900 (" in means_table(means)


REPLAYED_LENGTH = 150  # env steps per evaluated episode: the replayed expert (124 steps) succeeds within it


def test_a_real_eval_loop_with_a_success_and_a_failure_gives_each_episodes_success_and_score(tmp_path):
    """LeRobot's own eval loop, two EgoX envs at once: one replays the expert's actions for its seed and succeeds
    (its env then auto-resets while the other runs on), the other holds the first action and fails. The summary
    reads one success, one failure and each episode's final score."""
    import numpy as np
    import torch
    from lerobot.envs.factory import make_env
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.pretrained import PreTrainedPolicy
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
    from lerobot.scripts.lerobot_eval import eval_policy_all

    from lerobot_egox.envs.configuration_egox import EgoXEnvConfig
    from lerobot_egox.envs.egox_env import EgoXEnv
    from lerobot_egox.envs.rollout import expert_rollout

    class Replay(PreTrainedPolicy):
        """Plays one recorded action sequence per env (the last action once a sequence ends)."""

        config_class, name = ACTConfig, "replay"

        def __init__(self, plans: list[np.ndarray]) -> None:
            super().__init__(ACTConfig(device="cpu"))
            self.plans, self.step = plans, 0

        def reset(self) -> None:
            self.step = 0

        def get_optim_params(self) -> list:
            return []

        def forward(self, batch):
            raise NotImplementedError

        def predict_action_chunk(self, batch):
            raise NotImplementedError

        def select_action(self, batch) -> torch.Tensor:
            actions = np.stack([plan[min(self.step, len(plan) - 1)] for plan in self.plans])
            self.step += 1
            return torch.as_tensor(actions, dtype=torch.float32)

    image_size = (32, 32)
    env = EgoXEnv("xarm7", "sort", "id", image_size=image_size)
    expert = list(expert_rollout(env, EVAL_SEED, REPLAYED_LENGTH))
    assert expert[-1].info["is_success"] and len(expert) < REPLAYED_LENGTH
    still = np.stack([expert[0].action] * REPLAYED_LENGTH)
    env.reset(seed=EVAL_SEED + 1)
    still_score = sum(env.step(action)[1] for action in still)  # the env's reward: the task score's increase
    env.close()
    config = EgoXEnvConfig(embodiment="xarm7", task="sort", image_size=image_size, episode_length=REPLAYED_LENGTH)
    env_pre, env_post = config.get_env_processors()
    actions_out = PolicyProcessorPipeline(
        steps=[], to_transition=policy_action_to_transition, to_output=transition_to_policy_action
    )
    with torch.no_grad():
        info = eval_policy_all(
            envs=make_env(config, n_envs=2),
            policy=Replay([np.stack([t.action for t in expert]), still]),
            env_preprocessor=env_pre,
            env_postprocessor=env_post,
            preprocessor=PolicyProcessorPipeline(steps=[]),
            postprocessor=actions_out,
            n_episodes=2,
            start_seed=EVAL_SEED,
        )
    (tmp_path / "eval_info.json").write_text(json.dumps(info))
    summary, _ = eval_summary(tmp_path / "eval_info.json")
    assert summary["episode_successes"] == [True, False] and summary["success_rate"] == 0.5
    assert summary["episode_scores"] == pytest.approx([1.0, still_score]) and still_score < 1.0
