"""Does the offline loss on held-out actions fall with data, and does it track success? EgoScale's claim (d) on EgoX.

Holds out the last ``--val-episodes`` episodes of ``--data``; trains the policy with the stock ``lerobot-train`` on
nested subsets of the rest (the first ``ceil(f x pool)`` episodes for each fraction ``f``; batch 32, 2 workers,
the policy's fastest thread count, the same ``--steps`` for every subset); computes the held-out action loss of
each checkpoint with ``lerobot_egox.policies.offline_loss`` (the final checkpoints are the scaling points, the
intermediate ones a learning curve); fits ``L = a + b ln(D)`` with D the number of training frames (scipy's
``linregress``: a, b, their standard errors and the number of points; no fit on fewer than 3 points). Writes
``OUT/scaling.json`` and ``OUT/scaling.png``. Each training is cached under OUT and skipped when its record
exists; an interrupted one resumes from its last checkpoint, or restarts when it has none.

With ``--eval-episodes N``: each subset's final checkpoint through the stock ``lerobot-eval`` on N new scenes of
the data's env (the ``egox-collect`` settings in its ``meta/egox.json``) from seed 100,000, never collected, and
the correlations of held-out loss with success rate and with task score over the subsets (``OUT/evaluation.png``).

With ``--experiment RUN_DIR`` (an ``egox-experiment`` run): collects ``--heldout-demos`` new demos of every
evaluated (embodiment, task, variant) with ``egox-collect`` from seed 50,000 (disjoint from the collection seeds
0.. and the evaluation seeds 100,000..), computes each evaluated checkpoint's offline loss on them, and the
Pearson and Spearman correlations between offline loss and success rate per loss type (``OUT/experiment.json``,
``OUT/experiment.png``).

    .venv/bin/python benchmarks/bench_scaling.py --data data/z1_scoop_50 --fractions 0.125,0.25,0.5,1 \\
        --val-episodes 5 --steps 3000 --out outputs/bench_scaling [--eval-episodes 10] [--experiment outputs/exp_cpu]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from scipy import stats

from lerobot_egox.experiment.plans import COLLECT_ATTEMPTS_PER_DEMO, CPU_POLICY_ARGS, EVAL_SEED

BATCH_SIZE = 32
MIN_FIT_POINTS = 3  # a two-parameter fit on fewer points has no residual to estimate its uncertainty from
MIN_CORRELATION_POINTS = 3  # Pearson's and Spearman's p-values need at least 3 pairs
CONFIDENCE = 0.95  # of the fit's band
HELDOUT_SEED = 50_000  # first egox-collect seed of the held-out demos of --experiment
EVAL_BATCH_SIZE = 2  # lerobot-eval envs at once (--eval.batch_size)
DATA_SIZE = "training frames"  # what D counts
# The settings that make a training stage; a run folder refuses other values (the fractions may change).
STAGE_SETTINGS = ("data", "val_episodes", "steps", "policy", "extra_args", "checkpoint_every", "batch_size")


# ----- pure parts: subsets, fit, correlation -----------------------------------------------------------------------


def parse_fractions(text: str) -> list[float]:
    """``"0.125,0.25,0.5,1"`` -> increasing fractions in (0, 1]."""
    try:
        fractions = sorted({float(part) for part in text.split(",") if part.strip()})
    except ValueError:
        raise ValueError(
            f"--fractions {text!r}: give comma-separated numbers in (0, 1], e.g. 0.125,0.25,0.5,1"
        ) from None
    if not fractions or not all(0 < f <= 1 for f in fractions):
        raise ValueError(f"--fractions {text!r}: every fraction must lie in (0, 1]")
    return fractions


@dataclass(frozen=True)
class Split:
    """Held-out episodes (the last ones) and, per fraction, its training episodes (a prefix of the rest)."""

    held_out: list[int]
    subsets: dict[float, list[int]]


def split_episodes(n_episodes: int, val_episodes: int, fractions: Sequence[float]) -> Split:
    """The last ``val_episodes`` episodes are held out; fraction ``f`` trains on the first ``ceil(f x pool)`` of the
    other ``pool`` episodes, so the subsets are nested and never touch the held-out ones. Two fractions giving
    the same subset are refused (they would be one point counted twice)."""
    pool = n_episodes - val_episodes
    if val_episodes < 1 or pool < 1:
        raise ValueError(
            f"--val-episodes {val_episodes} of {n_episodes} episodes: hold out at least 1 and leave at least 1 to "
            "train on"
        )
    subsets: dict[float, list[int]] = {}
    for fraction in sorted(fractions):
        # ceil(f x pool), forgiving float error (0.28 x 25 is 7.000000000000001): 7 episodes, not 8
        episodes = list(range(max(1, math.ceil(fraction * pool - 1e-9))))
        same = [f for f, other in subsets.items() if other == episodes]
        if same:
            raise ValueError(
                f"fractions {same[0]:g} and {fraction:g} both train on {len(episodes)} of {pool} episodes: choose "
                "fractions further apart or a dataset with more episodes"
            )
        subsets[fraction] = episodes
    return Split(held_out=list(range(pool, n_episodes)), subsets=subsets)


def fit_log_law(sizes: Sequence[float], losses: Sequence[float]) -> dict:
    """Least-squares ``L = a + b ln(D)`` (scipy's ``linregress`` on ``ln D``): a, b, their standard errors, their
    covariance, R^2, the two-sided p-value of ``b = 0`` (Student t with n - 2 dof) and the number of points.
    Refuses fewer than 3 points or fewer than 3 distinct sizes."""
    sizes, losses = np.asarray(sizes, dtype=float), np.asarray(losses, dtype=float)
    if len(sizes) < MIN_FIT_POINTS or len(np.unique(sizes)) < MIN_FIT_POINTS:
        raise ValueError(
            f"a fit of L = a + b ln(D) needs at least {MIN_FIT_POINTS} points at distinct D (2 parameters plus one "
            f"degree of freedom for their uncertainty); got {len(sizes)} point(s) at {len(np.unique(sizes))} D"
        )
    if not (np.isfinite(losses).all() and (sizes > 0).all()):
        raise ValueError(f"the fit needs finite losses and positive D; got D={sizes.tolist()}, L={losses.tolist()}")
    x = np.log(sizes)
    fit = stats.linregress(x, losses)
    return {
        "a": float(fit.intercept),
        "b": float(fit.slope),
        "a_se": float(fit.intercept_stderr),
        "b_se": float(fit.stderr),
        # OLS: cov(a, b) = -mean(x) var(b)
        "cov_ab": float(-x.mean() * fit.stderr**2),
        "r2": float(fit.rvalue**2),
        "b_pvalue": float(fit.pvalue),
        "n_points": len(x),
        "dof": len(x) - 2,
        "D": DATA_SIZE,
    }


def fit_band(fit: dict, sizes: Sequence[float], confidence: float = CONFIDENCE) -> tuple[np.ndarray, np.ndarray]:
    """Pointwise ``confidence`` band of the fitted mean loss at ``sizes`` (Student t with the fit's dof)."""
    x = np.log(np.asarray(sizes, dtype=float))
    mean = fit["a"] + fit["b"] * x
    se = np.sqrt(fit["a_se"] ** 2 + x**2 * fit["b_se"] ** 2 + 2 * x * fit["cov_ab"])
    half = stats.t.ppf(0.5 + confidence / 2, fit["dof"]) * se
    return mean - half, mean + half


def correlate(losses: Sequence[float], successes: Sequence[float], outcome: str = "success rate") -> dict:
    """Pearson r and Spearman rho of offline loss against ``outcome`` (success rate, or a task score), with n and
    two-sided p-values; a ``refused`` reason instead when they are undefined (fewer than 3 pairs, or a constant
    side)."""
    n = len(losses)
    if n < MIN_CORRELATION_POINTS:
        return {"n": n, "refused": f"{n} pair(s); a correlation with a p-value needs at least {MIN_CORRELATION_POINTS}"}
    for name, values in (("offline loss", losses), (outcome, successes)):
        if len(set(values)) == 1:
            return {"n": n, "refused": f"every {name} is {values[0]:g}: a correlation with a constant is undefined"}
    pearson, spearman = stats.pearsonr(losses, successes), stats.spearmanr(losses, successes)
    return {
        "n": n,
        "pearson_r": float(pearson.statistic),
        "pearson_p": float(pearson.pvalue),
        "spearman_rho": float(spearman.statistic),
        "spearman_p": float(spearman.pvalue),
    }


# ----- stages: training and offline losses -------------------------------------------------------------------------


def _check_settings(out: Path, settings: dict) -> None:
    """Record the run's settings in ``OUT/settings.json``; a later run with other stage settings is refused."""
    path = out / "settings.json"
    if path.exists():
        recorded = json.loads(path.read_text())
        changed = [k for k in STAGE_SETTINGS if recorded.get(k) != settings[k]]
        if changed:
            raise SystemExit(
                f"{path}: this run folder was made with other settings ({', '.join(changed)}: "
                f"{[recorded.get(k) for k in changed]} here, {[settings[k] for k in changed]} now); "
                "choose another --out"
            )
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(settings, indent=2) + "\n")


def _train(
    data: Path, episodes: list[int], frames: int, out: Path, policy: str, extra: list[str], args, log: Path
) -> dict:
    """``lerobot-train`` on ``episodes`` of ``data`` into ``out``; returns its record (cached next to ``out``)."""
    from lerobot_egox.commands import (
        CPU_NUM_WORKERS,
        cpu_train_env,
        lerobot_resume_command,
        lerobot_train_command,
        run_command,
    )
    from lerobot_egox.experiment.plans import TRAIN_SEED
    from lerobot_egox.experiment.stages import CHECKPOINT

    record_path = out.parent / f"{out.name}.json"
    if record_path.exists():
        return json.loads(record_path.read_text())
    _losses_path(out).unlink(missing_ok=True)  # losses of an earlier attempt's checkpoints
    shutil.rmtree(out.parent.parent / "eval" / out.name, ignore_errors=True)  # and their evaluation
    start = time.monotonic()
    resumed = (out / CHECKPOINT / "train_config.json").is_file()
    if resumed:
        command = lerobot_resume_command(out)  # an interrupted run goes on from its last checkpoint
    else:
        shutil.rmtree(out, ignore_errors=True)  # killed before its first checkpoint: start again
        command = lerobot_train_command(
            data,
            out,
            [*CPU_POLICY_ARGS[policy], *extra, f"--dataset.episodes=[{','.join(map(str, episodes))}]"],
            args.steps,
            BATCH_SIZE,
            num_workers=CPU_NUM_WORKERS,
            save_freq=args.checkpoint_every,
            seed=TRAIN_SEED,
        )
    run_command(command, log=log, env=cpu_train_env(policy))
    # Checkpoint folders are named by step, zero-padded to 6 digits or those of --steps.
    checkpoints = sorted((p.name for p in (out / "checkpoints").iterdir() if p.name.isdigit()), key=int)
    record = {"episodes": episodes, "n_episodes": len(episodes), "frames": frames, "steps": args.steps}
    # A resumed training's earlier runs are not timed: the wall time is that of the run that finished it.
    record |= {"batch_size": BATCH_SIZE, "checkpoints": checkpoints, "resumed": resumed}
    record["final_run_wall_s"] = time.monotonic() - start
    record_path.write_text(json.dumps(record, indent=2) + "\n")
    return record


def _losses_path(train_dir: Path) -> Path:
    """The held-out losses of a training's checkpoints, by checkpoint folder."""
    return train_dir.parent / f"{train_dir.name}_losses.json"


def _cached_loss(cache: Path, key: str, compute) -> dict:
    """``compute()`` once per ``key``, kept in the JSON file ``cache``."""
    done = json.loads(cache.read_text()) if cache.exists() else {}
    if key not in done:
        done[key] = compute()
        cache.write_text(json.dumps(done, indent=2) + "\n")
    return done[key]


def _scaling_points(data: Path, repo_id: str, split: Split, lengths: list[int], args, out: Path) -> list[dict]:
    """Train every subset and return one row per checkpoint with its held-out loss; ``final`` marks the last."""
    from lerobot_egox.commands import CPU_NUM_WORKERS
    from lerobot_egox.policies.offline_loss import offline_action_loss

    extra = args.extra_args.split()
    rows = []
    for fraction, episodes in split.subsets.items():
        name = f"{len(episodes)}ep"
        frames = sum(lengths[e] for e in episodes)
        train_dir = out / "train" / name
        log = out / "logs" / f"train_{name}.log"
        record = _train(data, episodes, frames, train_dir, args.policy, extra, args, log)
        for folder in record["checkpoints"]:
            checkpoint = train_dir / "checkpoints" / folder / "pretrained_model"
            loss = _cached_loss(
                _losses_path(train_dir),
                folder,
                lambda checkpoint=checkpoint: offline_action_loss(
                    checkpoint, data, split.held_out, repo_id=repo_id, num_workers=CPU_NUM_WORKERS
                ),
            )
            row = {"fraction": fraction, "n_episodes": len(episodes), "frames": frames, "step": int(folder)}
            row |= {"samples_seen": int(folder) * BATCH_SIZE, "final": folder == record["checkpoints"][-1]}
            row |= {key: loss[key] for key in ("loss", "n_samples", "loss_type")}
            row["checkpoint"] = str(checkpoint)  # where it is now (the cached loss keeps the path it had)
            rows.append(row)
            kind = "final" if row["final"] else "intermediate"
            print(
                f"{fraction:>8g} {len(episodes):>8} {frames:>8} {row['step']:>7} {row['loss']:>12.5f}  {kind}",
                flush=True,
            )
    return rows


# ----- evaluation: the subsets' checkpoints in the data's env --------------------------------------------------------


def data_env(data: Path, episodes: int) -> dict:
    """The env of a dataset's demos: embodiment, task, variant and image size of the one ``egox-collect`` run its
    ``meta/egox.json`` names. Refuses other data, and demos whose seeds could reach the evaluation seeds: those of
    the run's recorded ``max_attempts`` (records that predate it: egox-collect's default for ``episodes``)."""
    path = data / "meta" / "egox.json"
    record = json.loads(path.read_text()) if path.is_file() else {}
    sources = record.get("sources", [])
    if [source.get("source") for source in sources] != ["egox-collect"]:
        raise SystemExit(
            f"{path}: --eval-episodes needs the demos of one egox-collect run alone (its settings name the env); "
            f"found sources {[source.get('source') for source in sources]}"
        )
    settings = sources[0]["settings"]
    last_seed = settings["seed"] + settings.get("max_attempts", COLLECT_ATTEMPTS_PER_DEMO * episodes) - 1
    if last_seed >= EVAL_SEED:
        raise SystemExit(
            f"{path}: the demos' seeds ({settings['seed']} up to {last_seed}) may reach the evaluation seeds from "
            f"{EVAL_SEED}: evaluation would not be on new scenes"
        )
    env = {key: settings[key] for key in ("embodiment", "task", "variant")}
    return env | {"image_size": list(record["image_size"]), "collect_seeds": [settings["seed"], last_seed]}


def _evaluations(finals: Sequence[dict], env: dict, episodes: int, episode_length: int, out: Path) -> list[dict]:
    """Each final checkpoint through the stock ``lerobot-eval`` on ``episodes`` scenes of ``env`` from
    ``EVAL_SEED``: its held-out loss with its success rate and score (Wilson and t intervals). Each run is cached
    in ``OUT/eval/<n>ep``; an interrupted one starts again."""
    from lerobot_egox.commands import lerobot_eval_command, run_command
    from lerobot_egox.experiment.results import eval_summary

    points = []
    for row in finals:
        folder = out / "eval" / f"{row['n_episodes']}ep"
        info, request_path = folder / "eval_info.json", folder / "request.json"
        request = {"checkpoint": row["checkpoint"], "episodes": episodes, "episode_length": episode_length}
        request |= {"seed": EVAL_SEED, "env": env}
        if request_path.is_file() and json.loads(request_path.read_text()) != request:
            shutil.rmtree(folder)  # made for another checkpoint or other settings
        if not info.is_file():
            if not (Path(row["checkpoint"]) / "config.json").is_file():
                raise SystemExit(
                    f"{row['checkpoint']}: no saved policy to evaluate; delete {out / 'train' / folder.name}.json to "
                    "train that subset again"
                )
            shutil.rmtree(folder, ignore_errors=True)
            command = lerobot_eval_command(
                row["checkpoint"],
                folder,
                env["embodiment"],
                env["task"],
                variant=env["variant"],
                n_episodes=episodes,
                batch_size=EVAL_BATCH_SIZE,
                image_size=tuple(env["image_size"]),
                episode_length=episode_length,
                seed=EVAL_SEED,
            )
            run_command(command, log=out / "logs" / f"eval_{folder.name}.log")
            request_path.write_text(json.dumps(request, indent=2) + "\n")
        summary, _ = eval_summary(info)
        if summary["n_episodes"] != episodes:
            raise SystemExit(f"{info}: {summary['n_episodes']} episodes, not --eval-episodes {episodes}; delete it")
        point = {key: row[key] for key in ("n_episodes", "frames", "loss", "loss_type", "checkpoint")}
        point |= {"eval_episodes": episodes, "eval_episode_length": episode_length, "eval_seed": EVAL_SEED}
        point |= {key: summary[key] for key in ("success_rate", "ci95", "score", "score_ci95")}
        point |= {key: summary[key] for key in ("episode_successes", "episode_scores")}
        points.append(point)
        print(
            f"{row['n_episodes']:>8} {row['loss']:>12.5f} {summary['success_rate']:>8.2f} {summary['score']:>8.3f}",
            flush=True,
        )
    return points


def evaluation_correlations(points: Sequence[dict]) -> dict[str, dict]:
    """``correlate`` of held-out loss with success rate and with score over the evaluated subsets."""
    losses = [p["loss"] for p in points]
    return {
        "success_rate": correlate(losses, [p["success_rate"] for p in points]),
        "score": correlate(losses, [p["score"] for p in points], outcome="score"),
    }


# ----- experiment: offline loss against success --------------------------------------------------------------------


def _experiment_points(run_dir: Path, demos: int, out: Path) -> tuple[list[dict], dict]:
    """Per evaluated row of an ``egox-experiment`` run: its checkpoint's offline loss on new demos of its
    (embodiment, task, variant) and its success rate; and the held-out demos' record."""
    from lerobot_egox.commands import CPU_NUM_WORKERS, console_script, run_command
    from lerobot_egox.policies.offline_loss import offline_action_loss

    results, plan_path = run_dir / "results.json", run_dir / "plan.json"
    for path in (results, plan_path):
        if not path.is_file():
            raise SystemExit(f"--experiment {run_dir}: no {path.name}; pass an egox-experiment run folder")
    rows, record = json.loads(results.read_text()), json.loads(plan_path.read_text())
    plan, seeds = record["plan"], record["seeds"]
    last_seed = HELDOUT_SEED + COLLECT_ATTEMPTS_PER_DEMO * demos - 1
    if not seeds["collect"][1] < HELDOUT_SEED <= last_seed < seeds["eval"][0]:
        raise SystemExit(
            f"{plan_path}: held-out demo seeds {HELDOUT_SEED}-{last_seed} must lie between the run's collection "
            f"seeds {seeds['collect']} and its evaluation seeds {seeds['eval']}; lower --heldout-demos"
        )
    (out / "experiment").mkdir(parents=True, exist_ok=True)
    points = []
    for number, row in enumerate(rows):
        checkpoint = run_dir / row["checkpoint"]
        if not (checkpoint / "config.json").is_file():
            raise SystemExit(
                f"{results}, row {number} ({row['embodiment']}:{row['task']} {row['variant']} {row['method']}), "
                f"field checkpoint: {checkpoint} holds no saved policy; re-run that training stage"
            )
        target = f"{row['embodiment']}_{row['task']}_{row['variant']}"
        demo_root = out / "experiment" / "demos" / f"{target}_{demos}"
        if not demo_root.exists():  # egox-collect publishes a dataset atomically
            command = [console_script("egox-collect"), f"--embodiment={row['embodiment']}", f"--task={row['task']}"]
            command += [f"--variant={row['variant']}", f"--episodes={demos}", f"--seed={HELDOUT_SEED}"]
            command += [f"--max_attempts={COLLECT_ATTEMPTS_PER_DEMO * demos}", f"--root={demo_root}"]
            command += ["--image_size", *map(str, plan["image_size"])]
            command += [f"--max_steps={plan['collect_max_steps']}"] if plan["collect_max_steps"] else []
            command += ["--keep_failed"] if plan["keep_failed"] else []
            run_command(command, log=out / "logs" / f"collect_{demo_root.name}.log")
        loss = _cached_loss(
            out / "experiment" / "losses.json",
            f"{row['checkpoint']} on {demo_root.name}",
            lambda checkpoint=checkpoint, demo_root=demo_root: offline_action_loss(
                checkpoint, demo_root, num_workers=CPU_NUM_WORKERS
            ),
        )
        point = {key: row[key] for key in ("embodiment", "task", "variant", "method", "success_rate", "n_episodes")}
        point |= {key: loss[key] for key in ("loss", "n_samples", "loss_type")}
        point |= {"checkpoint": row["checkpoint"], "held_out_demos": str(demo_root)}
        points.append(point)
        print(
            f"{target:<18} {row['method']:<20} {row['success_rate']:>8.2f} {loss['loss']:>10.5f}  {loss['loss_type']}",
            flush=True,
        )
    demos_record = {"seeds": [HELDOUT_SEED, last_seed], "per_target": demos, "settings_from": plan_path.as_posix()}
    return points, demos_record


def describe_correlation(correlation: dict) -> str:
    """One line of a ``correlate`` result: its refusal, or r, rho, their p-values and n."""
    c = correlation
    return c.get("refused") or (
        f"Pearson r {c['pearson_r']:.3f} (p {c['pearson_p']:.3g}), Spearman rho {c['spearman_rho']:.3f} "
        f"(p {c['spearman_p']:.3g}), n {c['n']}"
    )


def correlations_by_loss_type(points: Sequence[dict]) -> dict[str, dict]:
    """``correlate`` over the points of each loss type (losses of different types are never mixed)."""
    types = dict.fromkeys(p["loss_type"] for p in points)
    return {
        kind: correlate(
            [p["loss"] for p in points if p["loss_type"] == kind],
            [p["success_rate"] for p in points if p["loss_type"] == kind],
        )
        for kind in types
    }


# ----- figures ------------------------------------------------------------------------------------------------------


def plot_scaling(rows: Sequence[dict], fit: dict | None, note: str, path: Path) -> None:
    """Left: the final checkpoints' held-out loss against D with the fit and its band. Right: the learning curve of
    each subset, every checkpoint's held-out loss against the samples it had seen (not fitted)."""
    figure, (scaling, curves) = plt.subplots(1, 2, figsize=(11.0, 4.5))
    finals = [r for r in rows if r["final"]]
    scaling.plot([r["frames"] for r in finals], [r["loss"] for r in finals], "o", color="C0", label="final checkpoint")
    if fit is not None:
        grid = np.geomspace(min(r["frames"] for r in finals), max(r["frames"] for r in finals), 100)
        low, high = fit_band(fit, grid)
        label = f"L = {fit['a']:.4g} {fit['b']:+.3g} ln D ({fit['n_points']} points)"
        scaling.plot(grid, fit["a"] + fit["b"] * np.log(grid), color="C1", label=label)
        scaling.fill_between(grid, low, high, color="C1", alpha=0.2, label=f"{CONFIDENCE:.0%} band of the fit")
    scaling.set_xscale("log")
    scaling.set_xlabel(f"D ({DATA_SIZE})")
    scaling.set_ylabel(f"held-out action loss ({rows[0]['loss_type']})")
    scaling.set_title(note, fontsize="small", wrap=True)
    for frames in sorted({r["frames"] for r in rows}):
        curve = sorted((r for r in rows if r["frames"] == frames), key=lambda r: r["step"])
        curves.plot(
            [r["samples_seen"] for r in curve],
            [r["loss"] for r in curve],
            "o-",
            label=f"{curve[0]['n_episodes']} episodes, {frames} frames",
        )
    curves.set_xlabel("samples seen (step x batch)")
    curves.set_ylabel("held-out action loss")
    curves.set_title("learning curves: every checkpoint of each subset", fontsize="small")
    for ax in (scaling, curves):
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def plot_evaluation(points: Sequence[dict], correlations: dict[str, dict], path: Path) -> None:
    """Success rate and score of each subset's final checkpoint (with their 95% intervals) against its held-out
    loss, one panel each."""
    figure, axes = plt.subplots(1, 2, figsize=(10.0, 4.2))
    for ax, (key, interval, label) in zip(
        axes, (("success_rate", "ci95", "success rate"), ("score", "score_ci95", "task score")), strict=True
    ):
        for p in points:
            low, high = p[interval] if p[interval] is not None else (p[key], p[key])
            ax.errorbar(p["loss"], p[key], yerr=[[p[key] - low], [high - p[key]]], fmt="o", color="C0", capsize=3)
            ax.annotate(f"{p['n_episodes']} ep", (p["loss"], p[key]), textcoords="offset points", xytext=(5, 5))
        c = correlations[key]
        title = c.get("refused") or (
            f"Pearson r={c['pearson_r']:.2f} (p={c['pearson_p']:.2g}), "
            f"Spearman rho={c['spearman_rho']:.2f} (p={c['spearman_p']:.2g}), n={c['n']}"
        )
        ax.set_title(f"{label} against held-out loss\n{title}", fontsize="small")
        ax.set_xlabel(f"held-out action loss ({points[0]['loss_type']})")
        ax.set_ylabel(label)
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def plot_correlation(points: Sequence[dict], correlations: dict[str, dict], path: Path) -> None:
    """Success rate against offline loss, one panel per loss type, one marker per variant."""
    types = list(correlations)
    figure, axes = plt.subplots(1, len(types), figsize=(5.0 * len(types), 4.2), squeeze=False)
    for ax, kind in zip(axes[0], types, strict=True):
        for marker, variant in zip("os^", sorted({p["variant"] for p in points}), strict=False):
            chosen = [p for p in points if p["loss_type"] == kind and p["variant"] == variant]
            ax.plot([p["loss"] for p in chosen], [p["success_rate"] for p in chosen], marker, ls="none", label=variant)
            for p in chosen:
                ax.annotate(f"{p['embodiment']}:{p['task']} {p['method']}", (p["loss"], p["success_rate"]), fontsize=6)
        c = correlations[kind]
        title = c.get("refused") or (
            f"Pearson r={c['pearson_r']:.2f} (p={c['pearson_p']:.2g}), "
            f"Spearman rho={c['spearman_rho']:.2f} (p={c['spearman_p']:.2g}), n={c['n']}"
        )
        ax.set_title(f"{kind}\n{title}", fontsize="small")
        ax.set_xlabel("offline held-out action loss")
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


# ----- main ---------------------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="an EgoX dataset folder")
    parser.add_argument("--repo-id", help="its repo id (default local/<folder name>)")
    parser.add_argument("--fractions", default="0.125,0.25,0.5,1", help="comma-separated fractions of the pool")
    parser.add_argument("--val-episodes", type=int, default=5, help="the last N episodes, held out")
    parser.add_argument("--steps", type=int, required=True, help="lerobot-train steps of every subset")
    parser.add_argument("--checkpoint-every", type=int, help="steps (default: --steps / 4)")
    parser.add_argument("--policy", default="mxt_plus", choices=sorted(CPU_POLICY_ARGS))
    parser.add_argument(
        "--extra-args",
        default="",
        help='space-separated lerobot-train flags for every subset (pass as --extra-args="--policy.x=1 ...")',
    )
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_scaling"))
    parser.add_argument("--experiment", type=Path, help="an egox-experiment run folder: loss against success")
    parser.add_argument("--heldout-demos", type=int, default=10, help="new demos per evaluated target and variant")
    parser.add_argument(
        "--eval-episodes", type=int, default=0, help="lerobot-eval episodes of each final checkpoint (0: none)"
    )
    parser.add_argument("--eval-episode-length", type=int, default=0, help="env steps per episode (0: the task's)")
    args = parser.parse_args(argv)
    args.checkpoint_every = args.checkpoint_every or max(1, args.steps // 4)

    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    from lerobot_egox.commands import CommandError

    data, out = args.data.absolute(), args.out.absolute()
    repo_id = args.repo_id or f"local/{data.name}"
    try:
        fractions = parse_fractions(args.fractions)
        meta = LeRobotDatasetMetadata(repo_id, root=data)
        split = split_episodes(meta.total_episodes, args.val_episodes, fractions)
    except (ValueError, FileNotFoundError) as error:
        raise SystemExit(f"{data}: {error}") from None
    if args.eval_episodes < 0:
        raise SystemExit(f"--eval-episodes is a number of episodes >= 0, not {args.eval_episodes}")
    env = data_env(data, meta.total_episodes) if args.eval_episodes else None  # refused before any training
    lengths = [int(n) for n in meta.episodes["length"]]
    settings = {"data": str(data), "val_episodes": args.val_episodes, "steps": args.steps, "policy": args.policy}
    settings |= {"extra_args": args.extra_args, "checkpoint_every": args.checkpoint_every, "batch_size": BATCH_SIZE}
    _check_settings(out, settings | {"fractions": fractions})

    held_frames = sum(lengths[e] for e in split.held_out)
    print(f"held out: episodes {split.held_out} ({held_frames} frames) of {data}")
    print(f"{'fraction':>8} {'episodes':>8} {'frames':>8} {'step':>7} {'held-out loss':>12}  checkpoint")
    try:
        rows = _scaling_points(data, repo_id, split, lengths, args, out)
    except CommandError as error:
        raise SystemExit(str(error)) from None

    finals = [r for r in rows if r["final"]]
    result = {**settings, "fractions": fractions, "repo_id": repo_id, "held_out_episodes": split.held_out}
    result |= {"held_out_frames": held_frames, "D": DATA_SIZE, "loss_type": rows[0]["loss_type"]}
    result |= {"points": finals, "learning_curve": [r for r in rows if not r["final"]]}
    try:
        fit = fit_log_law([r["frames"] for r in finals], [r["loss"] for r in finals])
        note = (
            f"L = {fit['a']:.5g} (± {fit['a_se']:.2g}) {fit['b']:+.5g} (± {fit['b_se']:.2g}) ln D, "
            f"D = {DATA_SIZE}; {fit['n_points']} points carry the fit (R² {fit['r2']:.3f}, {fit['dof']} dof, "
            f"p(b = 0) {fit['b_pvalue']:.2g})"
        )
        result["fit"] = fit
    except ValueError as error:
        fit, note = None, f"no fit: {error}"
        result["fit"] = {"refused": str(error)}
    print(note)

    if env is not None:
        print(
            f"\n{'episodes':>8} {'held-out loss':>12} {'success':>8} {'score':>8}  ({env['embodiment']}:{env['task']})"
        )
        try:
            points = _evaluations(finals, env, args.eval_episodes, args.eval_episode_length, out)
        except CommandError as error:
            raise SystemExit(str(error)) from None
        correlations = evaluation_correlations(points)
        result["evaluation"] = {"env": env, "points": points, "correlations": correlations}
        plot_evaluation(points, correlations, out / "evaluation.png")
        for key, c in correlations.items():
            print(f"loss against {key}: {describe_correlation(c)}")

    if args.experiment:
        print(f"\n{'target':<18} {'method':<20} {'success':>8} {'loss':>10}  loss type")
        try:
            points, demos = _experiment_points(args.experiment.absolute(), args.heldout_demos, out)
        except CommandError as error:
            raise SystemExit(str(error)) from None
        correlations = correlations_by_loss_type(points)
        experiment = {"run": str(args.experiment.absolute()), "held_out_demos": demos, "points": points}
        experiment["correlations"] = correlations
        (out / "experiment.json").write_text(json.dumps(experiment, indent=2) + "\n")
        plot_correlation(points, correlations, out / "experiment.png")
        for kind, c in correlations.items():
            print(f"{kind}: {describe_correlation(c)}")
        result["experiment"] = {"file": "experiment.json", "correlations": correlations}

    (out / "scaling.json").write_text(json.dumps(result, indent=2) + "\n")
    plot_scaling(rows, fit, note, out / "scaling.png")
    print(f"wrote {out / 'scaling.json'} and {out / 'scaling.png'}", file=sys.stderr)


if __name__ == "__main__":
    main()
