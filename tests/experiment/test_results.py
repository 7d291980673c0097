import json

import pytest

from lerobot_egox.experiment.results import episode_metrics, markdown_table, mean_interval, wilson_interval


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
