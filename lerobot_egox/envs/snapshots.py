"""Egocentric snapshots of expert episodes, for looking at the scenes: ``python -m lerobot_egox.envs.snapshots``.

Writes one strip per (embodiment, task, variant) of main-camera frames at evenly spaced moments of a scripted
expert episode, e.g. ``docs/images/xarm7_sort_id.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from lerobot_egox.envs.registration import EMBODIMENT_NAMES, SIMULATED, TASK_NAMES, VARIANTS


def expert_frames(
    embodiment: str, task: str, variant: str, seed: int = 0, size: int = 256, count: int = 4
) -> tuple[list[np.ndarray], dict]:
    """``count`` main-camera frames spread over one expert episode (first and last included), and its final info."""
    from lerobot_egox.envs.egox_env import EgoXEnv
    from lerobot_egox.envs.rollout import expert_rollout

    env = EgoXEnv(embodiment, task, variant, image_size=(size, size))
    frames, info = [], {}
    for step in expert_rollout(env, seed):
        if not frames:
            frames.append(step.observation["pixels"]["main"])
        frames.append(step.next_observation["pixels"]["main"])
        info = step.info
    env.close()
    picks = np.linspace(0, len(frames) - 1, count).round().astype(int)
    return [frames[i] for i in picks], info


def main(argv: list[str] | None = None) -> None:
    from PIL import Image

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("docs/images"))
    parser.add_argument("--embodiments", nargs="+", default=list(EMBODIMENT_NAMES))
    parser.add_argument("--tasks", nargs="+", default=list(TASK_NAMES))
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS))
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--count", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for emb in args.embodiments:
        for task in (t for t in args.tasks if t in SIMULATED[emb]):
            for variant in args.variants:
                frames, info = expert_frames(emb, task, variant, args.seed, args.size, args.count)
                path = args.out / f"{emb}_{task}_{variant}.png"
                Image.fromarray(np.concatenate(frames, axis=1)).save(path)
                print(f"{path}: success={info['is_success']} score={info['score']:.2f}")


if __name__ == "__main__":
    main()
