"""benchmarks/bench_scaling.py: nested subsets disjoint from the held-out episodes, the log-law fit and its
uncertainty, the loss-success correlation per loss type, and (slow) the whole script through the stock CLIs."""

from __future__ import annotations

import importlib.util
import itertools
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import stats

SCRIPT = Path(__file__).parents[2] / "benchmarks" / "bench_scaling.py"
_spec = importlib.util.spec_from_file_location("bench_scaling", SCRIPT)
bench_scaling = sys.modules["bench_scaling"] = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_scaling)


@given(
    n_episodes=st.integers(2, 80),
    val_share=st.floats(0.01, 0.9),
    fractions=st.sets(st.sampled_from([0.05, 0.1, 0.125, 0.25, 0.3, 0.5, 0.75, 1.0]), min_size=1, max_size=5),
)
def test_subsets_are_nested_prefixes_disjoint_from_the_held_out_last_episodes(n_episodes, val_share, fractions):
    val = max(1, min(n_episodes - 1, round(val_share * n_episodes)))
    try:
        split = bench_scaling.split_episodes(n_episodes, val, fractions)
    except ValueError as error:
        assert "both train on" in str(error)  # two fractions rounding to one subset
        return
    pool = n_episodes - val
    assert split.held_out == list(range(pool, n_episodes))
    subsets = [split.subsets[f] for f in sorted(fractions)]
    for fraction, episodes in split.subsets.items():
        assert episodes == list(range(max(1, int(np.ceil(round(fraction * pool, 9))))))
        assert not set(episodes) & set(split.held_out)
    for smaller, larger in itertools.pairwise(subsets):
        assert set(smaller) < set(larger)


def test_subset_sizes_and_refusals():
    split = bench_scaling.split_episodes(45, 5, [0.125, 0.25, 0.5, 1])
    assert {f: len(e) for f, e in split.subsets.items()} == {0.125: 5, 0.25: 10, 0.5: 20, 1: 40}
    assert split.held_out == list(range(40, 45))
    assert len(bench_scaling.split_episodes(30, 5, [0.28]).subsets[0.28]) == 7  # 0.28 x 25 is 7.000000000000001
    with pytest.raises(ValueError, match=r"fractions 0\.1 and 0\.125 both train on 1 of 8 episodes"):
        bench_scaling.split_episodes(10, 2, [0.1, 0.125])
    with pytest.raises(ValueError, match="--val-episodes 5 of 5 episodes"):
        bench_scaling.split_episodes(5, 5, [1])
    with pytest.raises(ValueError, match=r"must lie in \(0, 1\]"):
        bench_scaling.parse_fractions("0.5,1.5")
    assert bench_scaling.parse_fractions("1,0.25, 0.5") == [0.25, 0.5, 1.0]


def test_fit_recovers_a_and_b_with_ordinary_least_squares_uncertainty():
    rng = np.random.default_rng(0)
    sizes = np.geomspace(1_000, 20_000, 6)
    a, b = 0.024, -0.003
    exact = bench_scaling.fit_log_law(sizes, a + b * np.log(sizes))
    assert exact["a"] == pytest.approx(a, abs=1e-12) and exact["b"] == pytest.approx(b, abs=1e-12)
    assert exact["n_points"] == 6 and exact["dof"] == 4 and exact["r2"] == pytest.approx(1.0)

    losses = a + b * np.log(sizes) + rng.normal(0, 2e-4, len(sizes))
    fit = bench_scaling.fit_log_law(sizes, losses)
    assert abs(fit["a"] - a) < 3 * fit["a_se"] and abs(fit["b"] - b) < 3 * fit["b_se"]
    # The standard errors and covariance are OLS's (numpy's polyfit covariance, scaled by the residuals / dof).
    (slope, intercept), cov = np.polyfit(np.log(sizes), losses, 1, cov=True)
    assert (fit["b"], fit["a"]) == pytest.approx((slope, intercept), rel=1e-9)
    assert fit["b_se"] == pytest.approx(np.sqrt(cov[0, 0]), rel=1e-6)
    assert fit["a_se"] == pytest.approx(np.sqrt(cov[1, 1]), rel=1e-6)
    assert fit["cov_ab"] == pytest.approx(cov[0, 1], rel=1e-6)
    # The slope's p-value is the two-sided t test of b = 0 with n - 2 dof.
    t = fit["b"] / fit["b_se"]
    assert fit["b_pvalue"] == pytest.approx(2 * stats.t.sf(abs(t), fit["dof"]), rel=1e-6)
    flat = bench_scaling.fit_log_law(sizes, a + rng.normal(0, 2e-4, len(sizes)))
    assert flat["b_pvalue"] > fit["b_pvalue"]
    # The band is t(0.975, dof) standard errors of the fitted mean wide on each side.
    low, high = bench_scaling.fit_band(fit, sizes)
    x = np.log(sizes)
    se = np.sqrt(np.einsum("ni,ij,nj->n", np.stack([x, np.ones_like(x)], 1), cov, np.stack([x, np.ones_like(x)], 1)))
    assert (high - low) / 2 == pytest.approx(stats.t.ppf(0.975, 4) * se, rel=1e-6)


def test_fit_refuses_fewer_than_three_points():
    with pytest.raises(ValueError, match=r"at least 3 points at distinct D.*got 2 point"):
        bench_scaling.fit_log_law([1_000, 2_000], [0.2, 0.1])
    with pytest.raises(ValueError, match=r"got 3 point.*at 2 D"):
        bench_scaling.fit_log_law([1_000, 2_000, 2_000], [0.2, 0.1, 0.11])


def test_correlations_per_loss_type_with_n_and_p_values_and_refusals():
    points = [
        {"loss_type": "mxt_action_loss/l1/absolute", "loss": loss, "success_rate": success}
        for loss, success in [(0.30, 0.1), (0.20, 0.4), (0.15, 0.5), (0.10, 0.9)]
    ]
    points += [{"loss_type": "act_l1_loss", "loss": 0.5, "success_rate": 0.0}]
    correlations = bench_scaling.correlations_by_loss_type(points)
    mxt = correlations["mxt_action_loss/l1/absolute"]
    assert mxt["n"] == 4 and mxt["spearman_rho"] == pytest.approx(-1.0) and mxt["pearson_r"] < -0.9
    assert 0 < mxt["pearson_p"] < 0.1 and 0 <= mxt["spearman_p"] < 0.1
    act = correlations["act_l1_loss"]  # never pooled with the MXT+ points
    assert act["n"] == 1 and "at least 3" in act["refused"] and "pearson_r" not in act
    flat = bench_scaling.correlate([0.3, 0.2, 0.1], [0.0, 0.0, 0.0])
    assert flat == {"n": 3, "refused": "every success rate is 0: a correlation with a constant is undefined"}


def test_evaluation_correlates_loss_with_success_and_with_score_separately():
    points = [
        {"loss": loss, "success_rate": success, "score": score}
        for loss, success, score in [(0.12, 0.0, 0.40), (0.11, 0.0, 0.55), (0.10, 0.0, 0.60), (0.09, 0.0, 0.80)]
    ]
    correlations = bench_scaling.evaluation_correlations(points)
    assert correlations["success_rate"]["refused"].startswith("every success rate is 0")
    score = correlations["score"]
    assert score["n"] == 4 and score["spearman_rho"] == pytest.approx(-1.0) and score["pearson_r"] < -0.9
    points[0]["score"] = points[1]["score"] = points[2]["score"] = points[3]["score"] = 0.5
    assert bench_scaling.evaluation_correlations(points)["score"]["refused"].startswith("every score is 0.5")


def _egox_record(root: Path, sources: list[dict]) -> Path:
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "egox.json").write_text(json.dumps({"image_size": [96, 128], "sources": sources}))
    return root


def test_the_data_env_is_read_from_its_egox_collect_settings_and_must_leave_the_eval_seeds_unused(tmp_path):
    collect = {"embodiment": "z1", "task": "scoop", "variant": "ood", "seed": 0, "keep_failed": False}
    data = _egox_record(tmp_path / "demos", [{"source": "egox-collect", "settings": collect}])
    env = bench_scaling.data_env(data, episodes=45)
    assert env == {
        "embodiment": "z1",
        "task": "scoop",
        "variant": "ood",
        "image_size": [96, 128],
        "collect_seeds": [0, 134],
    }
    last_free = _egox_record(tmp_path / "free", [{"source": "egox-collect", "settings": collect | {"seed": 99_865}}])
    assert bench_scaling.data_env(last_free, episodes=45)["collect_seeds"] == [99_865, 99_999]
    late = _egox_record(tmp_path / "late", [{"source": "egox-collect", "settings": collect | {"seed": 99_866}}])
    with pytest.raises(SystemExit, match=r"late/meta/egox.json: the demos' seeds \(99866 up to 100000\)"):
        bench_scaling.data_env(late, episodes=45)
    budget = collect | {"seed": 99_000, "max_attempts": 1_000}  # the run's recorded attempts, not the default's
    assert bench_scaling.data_env(
        _egox_record(tmp_path / "budget", [{"source": "egox-collect", "settings": budget}]), episodes=45
    )["collect_seeds"] == [99_000, 99_999]
    more = _egox_record(tmp_path / "more", [{"source": "egox-collect", "settings": budget | {"max_attempts": 1_001}}])
    with pytest.raises(SystemExit, match=r"more/meta/egox.json: the demos' seeds \(99000 up to 100000\)"):
        bench_scaling.data_env(more, episodes=45)
    mixed = [{"source": "egox-collect", "settings": collect}, {"source": "egodex", "settings": {}}]
    with pytest.raises(SystemExit, match=r"mixed/meta/egox.json: .*found sources \['egox-collect', 'egodex'\]"):
        bench_scaling.data_env(_egox_record(tmp_path / "mixed", mixed), episodes=45)
    converted = _egox_record(tmp_path / "converted", [{"source": "egodex", "settings": {}}])
    with pytest.raises(SystemExit, match=r"converted/meta/egox.json: .*found sources \['egodex'\]"):
        bench_scaling.data_env(converted, episodes=45)
    with pytest.raises(SystemExit, match=r"missing/meta/egox.json: .*found sources \[\]"):
        bench_scaling.data_env(tmp_path / "missing", episodes=45)


@pytest.mark.slow
def test_the_script_trains_nested_subsets_fits_and_resumes(tmp_path, capsys):
    """Seven synthetic xArm7 episodes, the last two held out; 2, 3 and 5 training episodes, 4 steps each."""
    from lerobot_egox.synthetic import write_synthetic_dataset

    data = write_synthetic_dataset(tmp_path / "xarm7", embodiments=("xarm7",), episodes=7, frames=30, seed=2)
    out = tmp_path / "out"
    argv = [
        f"--data={data}",
        "--fractions=0.25,0.5,1",
        "--val-episodes=2",
        "--steps=4",
        "--checkpoint-every=2",
        "--extra-args=--policy.chunk_size=8 --policy.n_action_steps=4 --policy.dream_offsets=[2,4]",
        f"--out={out}",
    ]
    bench_scaling.main(argv)
    result = json.loads((out / "scaling.json").read_text())
    assert result["held_out_episodes"] == [5, 6] and result["held_out_frames"] == 60
    assert [(p["n_episodes"], p["frames"], p["step"]) for p in result["points"]] == [
        (2, 60, 4),
        (3, 90, 4),
        (5, 150, 4),
    ]
    assert [(p["n_episodes"], p["step"]) for p in result["learning_curve"]] == [(2, 2), (3, 2), (5, 2)]
    assert all(np.isfinite(p["loss"]) and p["n_samples"] == 60 for p in result["points"])
    assert result["fit"]["n_points"] == 3 and result["D"] == "training frames"
    assert (out / "scaling.png").read_bytes()[:4] == b"\x89PNG"
    for n, episodes in ((2, [0, 1]), (5, [0, 1, 2, 3, 4])):
        config = json.loads((out / "train" / f"{n}ep/checkpoints/last/pretrained_model/train_config.json").read_text())
        assert config["dataset"]["episodes"] == episodes and config["batch_size"] == 32
    assert "points carry the fit" in capsys.readouterr().out

    # As if killed after the step-2 checkpoint of the 3-episode subset: it resumes there, the rest is cached.
    checkpoints = out / "train" / "3ep" / "checkpoints"
    (out / "train" / "3ep.json").unlink()
    shutil.rmtree(checkpoints / "000004")
    (checkpoints / "last").unlink()
    os.symlink("000002", checkpoints / "last")
    bench_scaling.main(argv)
    assert "--resume=true" in (out / "logs" / "train_3ep.log").read_text()
    assert (out / "logs" / "train_2ep.log").read_text().count("$ ") == 1
    again = json.loads((out / "scaling.json").read_text())
    assert [p["step"] for p in again["points"]] == [4, 4, 4]

    with pytest.raises(SystemExit, match="other settings \\(steps"):
        bench_scaling.main([*argv, "--steps=6"])


@pytest.mark.slow
def test_the_subsets_final_checkpoints_are_evaluated_on_new_scenes_of_the_datas_env(tmp_path):
    """Five real Z1 Scoop demos (egox-collect, 24 steps), the last held out; 1, 2 and 4 training episodes, 2 steps
    each; every final checkpoint through lerobot-eval, one 6-step episode from seed 100,000."""
    from lerobot_egox.scripts.collect import main as collect

    data = tmp_path / "z1_scoop"
    argv = ["--embodiment=z1", "--task=scoop", "--episodes=5", f"--root={data}", "--max_steps=24", "--keep_failed"]
    assert collect([*argv, "--image_size", "32", "32"]) == 0
    out = tmp_path / "out"
    argv = [
        f"--data={data}",
        "--fractions=0.25,0.5,1",
        "--val-episodes=1",
        "--steps=2",
        "--extra-args=--policy.chunk_size=8 --policy.n_action_steps=4 --policy.dream_offsets=[2,4]",
        f"--out={out}",
        "--eval-episodes=1",
        "--eval-episode-length=6",
    ]
    bench_scaling.main(argv)
    evaluation = json.loads((out / "scaling.json").read_text())["evaluation"]
    assert evaluation["env"] == {
        "embodiment": "z1",
        "task": "scoop",
        "variant": "id",
        "image_size": [32, 32],
        "collect_seeds": [0, 14],
    }
    assert [(p["n_episodes"], p["eval_episodes"], p["eval_seed"]) for p in evaluation["points"]] == [
        (1, 1, 100_000),
        (2, 1, 100_000),
        (4, 1, 100_000),
    ]
    for point in evaluation["points"]:
        log = (out / "logs" / f"eval_{point['n_episodes']}ep.log").read_text()
        assert f"--policy.path={point['checkpoint']}" in log and "--env.episode_length=6" in log
        assert "--seed=100000" in log and "--env.embodiment=z1" in log
    assert set(evaluation["correlations"]) == {"success_rate", "score"}
    assert (out / "evaluation.png").read_bytes()[:4] == b"\x89PNG"
    bench_scaling.main(argv)  # cached: no second lerobot-eval
    assert (out / "logs" / "eval_1ep.log").read_text().count("$ ") == 1
    bench_scaling.main([*argv[:-1], "--eval-episode-length=4"])  # another request: evaluated again
    assert (out / "logs" / "eval_1ep.log").read_text().count("$ ") == 2
    evaluation = json.loads((out / "scaling.json").read_text())["evaluation"]
    assert {p["eval_episode_length"] for p in evaluation["points"]} == {4}


@pytest.mark.slow
def test_loss_against_success_of_an_experiment_run(tmp_path):
    """The smoke plan of egox-experiment, then its checkpoints' offline loss on new demos (seeds from 50,000)."""
    from lerobot_egox.scripts.experiment import main as experiment
    from lerobot_egox.synthetic import write_synthetic_dataset

    run = tmp_path / "smoke"
    assert experiment(["--plan", "smoke", "--out", str(run), "--no_progress"]) == 0
    data = write_synthetic_dataset(tmp_path / "z1", embodiments=("z1",), episodes=4, frames=24, seed=2)
    out = tmp_path / "out"
    bench_scaling.main(
        [
            f"--data={data}",
            "--fractions=0.3,0.6,1",
            "--val-episodes=1",
            "--steps=2",
            "--extra-args=--policy.chunk_size=8 --policy.n_action_steps=4 --policy.dream_offsets=[2,4]",
            f"--out={out}",
            f"--experiment={run}",
            "--heldout-demos=1",
        ]
    )
    experiment_record = json.loads((out / "experiment.json").read_text())
    rows = json.loads((run / "results.json").read_text())
    assert len(experiment_record["points"]) == len(rows)
    assert experiment_record["held_out_demos"]["seeds"] == [50_000, 50_002]
    assert {p["loss_type"] for p in experiment_record["points"]} == set(experiment_record["correlations"])
    assert {"act_l1_loss", "mxt_action_loss/l1/absolute"} <= set(experiment_record["correlations"])
    for demos in (out / "experiment" / "demos").iterdir():
        assert json.loads((demos / "meta" / "info.json").read_text())["total_episodes"] == 1
    assert (out / "experiment.png").read_bytes()[:4] == b"\x89PNG"
