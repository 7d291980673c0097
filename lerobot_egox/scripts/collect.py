"""``egox-collect``: record scripted-expert episodes in the MuJoCo world as an EgoX dataset.

Example: ``egox-collect --embodiment=xarm7 --task=sort --variant=id --episodes=10 --root=data/xarm7_sort``.
Only successful episodes are kept unless ``--keep_failed``; the dataset is written through
:class:`lerobot_egox.dataset_writer.EgoXDatasetWriter` (atomic: a failed run leaves nothing under ``--root``).
For the simulated human, ``--retarget_hand=xarm7|g1`` also writes its fingertips retargeted to that robot's hand
joints into ``ee_joints``, as ``egox-convert --retarget_hand`` does for recorded human data.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_egox import layout
from lerobot_egox.library_output import quiet_library_output
from lerobot_egox.scripts.flags import add_flag

DEFAULT_ATTEMPTS_PER_EPISODE = 3  # --max_attempts defaults to this many expert attempts (seeds) per kept episode
DEFAULT_FRAMES_AFTER_SUCCESS = 30  # 2 s at layout.FPS: the expert's last motion (a release and lift) takes about 1 s


def slot_values(vector: layout.Vector, values: np.ndarray, sizes: dict[str, int]) -> dict[str, np.ndarray]:
    """The slots an embodiment fills (leading ``sizes[slot]`` dims) of a flat EgoX vector."""
    split = vector.split(values)
    return {slot: split[slot][:size] for slot, size in sizes.items()}


def retargeted_ee_joints(frames: list[dict], hand: str) -> tuple[np.ndarray, np.ndarray]:
    """The ``ee_joints`` slot (N, EE_JOINT_DIM) and its validity for one simulated human episode's ``add_frame``
    arguments: the fingertips of its state (wrist frame) retargeted to the hand joints of ``hand``."""
    from lerobot_egox.hand_retargeting import hand_retargeter

    tips = {
        side: np.stack([frame["state"][f"{side}_ee_keypoints"] for frame in frames]).reshape(len(frames), -1, 3)
        for side in layout.SIDES
    }
    return hand_retargeter(hand).retarget_episode(tips, {side: np.ones(t.shape[:2], bool) for side, t in tips.items()})


def collect(
    root: str | Path,
    embodiment: str,
    task: str,
    variant: str = "id",
    episodes: int = 10,
    seed: int = 0,
    image_size: tuple[int, int] = layout.DEFAULT_IMAGE_SIZE,
    keep_failed: bool = False,
    max_attempts: int | None = None,
    max_steps: int | None = None,
    repo_id: str | None = None,
    progress: bool = True,
    retarget_hand: str | None = None,
    frames_after_success: int = DEFAULT_FRAMES_AFTER_SUCCESS,
) -> dict:
    """Record ``episodes`` expert episodes (seeds ``seed``, ``seed + 1``, ...) into an EgoX dataset at ``root``;
    with ``retarget_hand`` (the human only), the kept episodes' fingertips also retargeted to that robot's hand.
    An episode goes on for up to ``frames_after_success`` steps after the task is first solved while the expert
    finishes its last motion (:func:`~lerobot_egox.envs.rollout.expert_rollout`), and is kept when the task is
    solved at its last frame.

    Returns counts: ``kept``, ``attempts``, ``successes`` and ``frames``. Raises if fewer than ``episodes``
    episodes could be kept within ``max_attempts`` (default ``DEFAULT_ATTEMPTS_PER_EPISODE * episodes``), so the
    seeds used lie in ``[seed, seed + max_attempts)``; ``meta/egox.json`` records ``max_attempts`` with the seed.
    """
    from lerobot_egox.dataset_writer import EgoXDatasetWriter
    from lerobot_egox.envs.egox_env import EgoXEnv
    from lerobot_egox.envs.registration import simulated_task
    from lerobot_egox.envs.rollout import expert_rollout
    from lerobot_egox.hand_retargeting import RETARGET_HANDS, retarget_settings

    if retarget_hand is not None and (embodiment != "human" or retarget_hand not in RETARGET_HANDS):
        raise ValueError(
            f"--retarget_hand retargets the human's hands onto a robot hand of {list(RETARGET_HANDS)}; got "
            f"--retarget_hand={retarget_hand} for --embodiment={embodiment}"
        )
    env = EgoXEnv(embodiment, task, variant, image_size=image_size)
    spec = env.robot.spec
    state_sizes = spec.slot_sizes(layout.STATE_KEY)
    action_sizes = spec.slot_sizes(layout.ACTION_KEY)
    steps = max_steps or simulated_task(task).episode_steps
    max_attempts = max_attempts or DEFAULT_ATTEMPTS_PER_EPISODE * episodes
    counts = {"kept": 0, "attempts": 0, "successes": 0, "frames": 0}
    settings = {"embodiment": embodiment, "task": task, "variant": variant, "seed": seed, "keep_failed": keep_failed}
    settings["max_attempts"] = max_attempts
    settings["frames_after_success"] = frames_after_success
    settings |= retarget_settings(retarget_hand)
    writer = EgoXDatasetWriter(root, repo_id=repo_id, image_size=image_size, source="egox-collect", settings=settings)
    bar = tqdm(total=episodes, desc=f"{embodiment}/{task}/{variant}", unit="episode", disable=not progress)
    with writer:
        while counts["kept"] < episodes:
            if counts["attempts"] >= max_attempts:
                raise RuntimeError(
                    f"only {counts['kept']} of {episodes} episodes kept after {max_attempts} attempts "
                    f"({embodiment}/{task}/{variant}); pass --keep_failed or more --max_attempts"
                )
            episode_seed = seed + counts["attempts"]
            counts["attempts"] += 1
            frames, info = [], {}
            for step in expert_rollout(env, episode_seed, steps, frames_after_success):
                frames.append(
                    {
                        "embodiment": embodiment,
                        "image": step.observation["pixels"]["main"],
                        "task": env.task_description,
                        "state": slot_values(layout.STATE, step.observation["agent_pos"], state_sizes),
                        "action": slot_values(layout.ACTION, step.action, action_sizes),
                    }
                )
                info = step.info
            counts["successes"] += bool(info["is_success"])
            if info["is_success"] or keep_failed:
                if retarget_hand is not None:
                    ee_joints, valid = retargeted_ee_joints(frames, retarget_hand)
                    for frame, values, ok in zip(frames, ee_joints, valid, strict=True):
                        frame["state"]["ee_joints"], frame["state_valid"] = values, {"ee_joints": ok}
                for frame in frames:
                    writer.add_frame(**frame)
                counts["frames"] += len(frames)
                writer.save_episode()
                counts["kept"] += 1
                bar.update(1)
            bar.set_postfix(success=f"{counts['successes']}/{counts['attempts']}")
    bar.close()
    env.close()
    return counts


def main(argv: list[str] | None = None) -> int:
    from lerobot_egox.envs.registration import EMBODIMENTS, TASKS, VARIANTS
    from lerobot_egox.hand_retargeting import RETARGET_HANDS

    parser = argparse.ArgumentParser(prog="egox-collect", description=__doc__.split("\n\n")[0])
    parser.add_argument("--embodiment", required=True, choices=list(EMBODIMENTS))
    parser.add_argument("--task", required=True, choices=list(TASKS))
    parser.add_argument("--variant", default="id", choices=VARIANTS)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--root", required=True, help="dataset directory to create (must not exist)")
    add_flag(parser, "--repo_id", deprecated="--repo-id", help="dataset repo id (default local/<root name>)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode; later ones count up")
    add_flag(
        parser,
        "--image_size",
        deprecated="--image-size",
        type=int,
        nargs=2,
        default=list(layout.DEFAULT_IMAGE_SIZE),
        metavar=("H", "W"),
        help="rendered image size in pixels",
    )
    add_flag(
        parser,
        "--keep_failed",
        deprecated="--keep-failed",
        action="store_true",
        help="also keep episodes the expert did not solve",
    )
    add_flag(
        parser,
        "--max_attempts",
        deprecated="--max-attempts",
        type=int,
        help=f"default: {DEFAULT_ATTEMPTS_PER_EPISODE} x --episodes",
    )
    add_flag(parser, "--max_steps", deprecated="--max-steps", type=int, help="default: the task's episode length")
    parser.add_argument(
        "--frames_after_success",
        type=int,
        default=DEFAULT_FRAMES_AFTER_SUCCESS,
        help="steps recorded after the task is first solved, while the expert finishes its last motion",
    )
    parser.add_argument(
        "--retarget_hand",
        choices=RETARGET_HANDS,
        help="human only: also write the fingertips retargeted to this robot's hand joints (ee_joints)",
    )
    args = parser.parse_args(argv)
    quiet_library_output()
    counts = collect(
        args.root,
        args.embodiment,
        args.task,
        args.variant,
        episodes=args.episodes,
        seed=args.seed,
        image_size=tuple(args.image_size),
        keep_failed=args.keep_failed,
        max_attempts=args.max_attempts,
        max_steps=args.max_steps,
        repo_id=args.repo_id,
        retarget_hand=args.retarget_hand,
        frames_after_success=args.frames_after_success,
    )
    print(
        f"{args.root}: kept {counts['kept']} episodes ({counts['frames']} frames); expert success "
        f"{counts['successes']}/{counts['attempts']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
