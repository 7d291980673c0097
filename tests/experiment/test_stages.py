import re

import pytest

from lerobot_egox.envs.registration import SIMULATED
from lerobot_egox.experiment.plans import EVAL_SEED, METHODS, PLANS, PROCESS_START_S, Target
from lerobot_egox.experiment.stages import CELL_ORDER, Stage, build_stages, cells_first


def by_name(stages):
    return {stage.name: stage for stage in stages}


def merged_pairs(merge_stage, stages):
    """(embodiment, task) of every dataset a merge stage reads."""
    return {(stages[name].info["embodiment"], stages[name].info["task"]) for name in merge_stage.inputs}


def test_paper_plan_holds_out_each_target_in_its_own_pretraining():
    plan = PLANS["paper"]
    stages = by_name(build_stages(plan))
    every_pair = {(e, t) for e, tasks in SIMULATED.items() for t in tasks}
    assert len(plan.targets) == 10 and plan.target_demos == 50
    for target in plan.targets:
        merge = stages[f"merge/pretrain_mix_without_{target.name}"]
        assert merged_pairs(merge, stages) == every_pair - {(target.embodiment, target.task)}
        finetune = stages[f"train/mxt_plus_pretrained/{target.name}"]
        pretrain = stages[finetune.inputs[1]]
        assert pretrain.inputs == (merge.name,)
        assert any(arg == f"--policy.path={pretrain.checkpoint}" for arg in finetune.command)
        assert "--policy.preset=paper" in pretrain.command


def test_shared_pretraining_holds_out_every_target_and_keeps_every_embodiment():
    plan = PLANS["cpu"]
    stages = by_name(build_stages(plan))
    pairs = merged_pairs(stages["merge/pretrain_mix"], stages)
    held = {(t.embodiment, t.task) for t in plan.targets}
    assert not pairs & held
    assert {("human", "sort"), ("human", "scoop")} <= pairs
    assert {e for e, _ in pairs} == set(SIMULATED)  # every embodiment, by its other task


@pytest.mark.parametrize(("plan_name", "n_targets"), [("paper", 10), ("cpu", 5)])
def test_mxt_ablation_only_for_the_fig4_scoop_targets(plan_name, n_targets):
    stages = build_stages(PLANS[plan_name])
    mxt = {
        (s.info["embodiment"], s.info["task"])
        for s in stages
        if s.kind == "eval" and s.info["method"] == "mxt_pretrained"
    }
    assert mxt == {("xarm7", "scoop"), ("locoman", "scoop"), ("z1", "scoop")}
    evals = [s for s in stages if s.kind == "eval"]
    assert len(evals) == n_targets * 3 * 2 + 3 * 2
    assert {s.info["variant"] for s in evals} == {"id", "ood"}


def test_cpu_plan_trains_each_policy_on_its_fastest_thread_count():
    stages = by_name(build_stages(PLANS["cpu"]))
    assert stages["train/act/z1_scoop"].env == {"OMP_NUM_THREADS": "2"}
    assert stages["train/mxt_plus_scratch/z1_scoop"].env == {"OMP_NUM_THREADS": "1"}
    assert stages["pretrain/mxt"].env == {"OMP_NUM_THREADS": "1"}
    assert all(not s.env for s in stages.values() if s.kind != "train")


def test_act_baseline_uses_stock_act_with_mxt_chunk():
    stages = by_name(build_stages(PLANS["cpu"]))
    act = stages["train/act/z1_scoop"].command
    assert "--policy.type=act" in act and "--policy.pretrained_backbone_weights=null" in act
    assert "--policy.chunk_size=30" in act and "--policy.dim_model=256" in act


@pytest.mark.parametrize("plan_name", sorted(PLANS))
def test_every_collection_names_its_frames_after_success(plan_name):
    """egox-collect's tail after success shapes the demos: passed explicitly, it is part of the stage key, so demos
    collected with another tail are not taken for these."""
    from lerobot_egox.scripts.collect import DEFAULT_FRAMES_AFTER_SUCCESS

    collections = [stage for stage in build_stages(PLANS[plan_name]) if stage.kind == "collect"]
    assert collections
    for stage in collections:
        assert f"--frames_after_success={DEFAULT_FRAMES_AFTER_SUCCESS}" in stage.command


@pytest.mark.parametrize("plan_name", sorted(PLANS))
def test_evaluation_seeds_are_disjoint_from_collection_seeds(plan_name):
    for stage in build_stages(PLANS[plan_name]):
        args = dict(a.lstrip("-").split("=", 1) for a in stage.command[1:] if a.startswith("--") and "=" in a)
        if stage.kind == "collect":
            assert int(args["seed"]) + int(args["max_attempts"]) <= EVAL_SEED
        if stage.kind == "eval":
            assert int(args["seed"]) == EVAL_SEED


def test_a_plan_whose_collections_could_reach_the_evaluation_seeds_is_refused():
    from dataclasses import replace

    largest = replace(PLANS["smoke"], target_demos=EVAL_SEED // 3, pretrain_demos=1)  # seeds 0 to 99,998
    assert largest.collect_seeds() == (0, EVAL_SEED - 2) and build_stages(largest)
    with pytest.raises(ValueError, match=f"collection seeds reach {EVAL_SEED + 1}, the evaluation seeds start at"):
        build_stages(replace(largest, pretrain_demos=EVAL_SEED // 3 + 1))


def test_a_changed_setting_changes_the_keys_of_that_stage_and_its_dependents_only():
    plan = PLANS["smoke"]
    before = by_name(build_stages(plan))
    from dataclasses import replace

    after = by_name(build_stages(replace(plan, finetune_steps=plan.finetune_steps + 1)))
    changed = {name for name in before if before[name].key != after[name].key}
    assert changed == {
        "train/mxt_plus_pretrained/z1_scoop",
        "train/mxt_pretrained/z1_scoop",
        *(f"eval/{m}/z1_scoop/{v}" for m in ("mxt_plus_pretrained", "mxt_pretrained") for v in ("id", "ood")),
    }
    after = by_name(build_stages(replace(plan, pretrain_demos=plan.pretrain_demos + 1)))
    changed = {name for name in before if name in after and before[name].key != after[name].key}
    assert "merge/pretrain_mix" in changed and "pretrain/mxt_plus" in changed
    assert "train/act/z1_scoop" not in changed and "eval/act/z1_scoop/id" not in changed


def test_stage_folders_carry_the_key_and_commands_use_relative_paths():
    for stage in build_stages(PLANS["smoke"]):
        assert re.fullmatch(rf"{stage.kind}/[a-z0-9_]+-{stage.key[:10]}", stage.directory)
        paths = [a.split("=", 1)[1] for a in stage.command[1:] if a.startswith(("--root=", "--output_dir=", "--out="))]
        assert paths == [stage.output]


def test_pretrainings_are_estimated_at_the_mixture_step_cost():
    plan = PLANS["cpu"]
    stages = by_name(build_stages(plan))
    for policy_type in ("mxt_plus", "mxt"):
        assert plan.pretrain_step_s[policy_type] > plan.step_s[policy_type]
        pretrain = stages[f"pretrain/{policy_type}"]
        assert pretrain.estimate_s == pytest.approx(
            PROCESS_START_S + plan.pretrain_steps * plan.pretrain_step_s[policy_type]
        )
        finetune = stages[f"train/{policy_type}_pretrained/xarm7_scoop"]
        assert finetune.estimate_s == pytest.approx(PROCESS_START_S + plan.finetune_steps * plan.step_s[policy_type])


def test_cpu_plan_fits_twelve_hours_in_stages_under_two_hours():
    stages = build_stages(PLANS["cpu"])
    assert sum(s.estimate_s for s in stages) < 12 * 3600
    assert max(s.estimate_s for s in stages) < 2 * 3600
    targets = {str(t) for t in PLANS["cpu"].targets}
    assert {"xarm7:scoop", "locoman:scoop", "z1:scoop"} <= targets
    assert sum(t.endswith(":sort") for t in targets) >= 2


def test_target_parsing_names_the_choices():
    assert Target.parse("xarm7:scoop") == Target("xarm7", "scoop")
    with pytest.raises(ValueError, match="EMBODIMENT:TASK"):
        Target.parse("human:sort")
    with pytest.raises(ValueError, match="EMBODIMENT:TASK"):
        Target.parse("xarm7-scoop")


@pytest.mark.parametrize("plan_name", sorted(PLANS))
def test_stages_serve_one_cell_at_a_time_with_act_last_in_each_target(plan_name):
    plan = PLANS[plan_name]
    stages = build_stages(plan)
    position = {stage.name: index for index, stage in enumerate(stages)}
    for stage in stages:
        assert all(position[name] < position[stage.name] for name in stage.inputs), stage.name
    # Each evaluation directly follows its training or its sibling evaluation.
    for index, stage in enumerate(stages):
        if stage.kind == "eval":
            before = stages[index - 1]
            assert before.name in stage.inputs or (before.kind == "eval" and before.inputs == stage.inputs)
    order = [(s.info["embodiment"], s.info["task"], s.info["method"]) for s in stages if s.kind == "eval"]
    targets = [(t.embodiment, t.task) for t in plan.targets]
    assert [(e, t) for e, t, _ in order] == sorted(((e, t) for e, t, _ in order), key=targets.index)
    for target in targets:
        methods = list(dict.fromkeys(m for e, t, m in order if (e, t) == target))
        documented = ("mxt_plus_scratch", "mxt_plus_pretrained", "mxt_pretrained", "act")  # docs/experiments.md
        assert methods == [m for m in documented if m in methods]
    # The first cell needs only its target's demos: no pretraining runs before the first result.
    first_eval = next(index for index, stage in enumerate(stages) if stage.kind == "eval")
    assert [s.kind for s in stages[:first_eval]] == ["collect", "train"]


def test_cell_order_covers_every_method_and_keeps_every_stage():
    assert sorted(CELL_ORDER) == sorted(METHODS)
    stages = build_stages(PLANS["smoke"])
    loose = Stage("collect/unused", "collect", ("egox-collect",), (), "0" * 64, "collect/unused-0000000000", 1.0)
    reordered = cells_first([*reversed(stages), loose], PLANS["smoke"].targets)
    assert sorted(s.key for s in reordered) == sorted(s.key for s in [*stages, loose])
    assert len(reordered) == len(stages) + 1
