"""The LeRobot env config ``egox``: ``lerobot-eval --env.type=egox --env.embodiment=... --env.task=...``."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.envs.utils import freeze_after_episode_end
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from lerobot_egox import layout
from lerobot_egox.envs import registration
from lerobot_egox.envs.registration import SIMULATED, VARIANTS, gym_id


def task_group_name(embodiment: str, task: str, variant: str) -> str:
    """The name ``lerobot-eval`` reports an EgoX env under (``eval_info.json`` ``task_group``, video folders),
    e.g. ``xarm7_sort_id``."""
    return f"{embodiment}_{task}_{variant}"


def split_task_group_name(name: str) -> tuple[str, str, str]:
    """(embodiment, task, variant) of a :func:`task_group_name` name; ``ValueError`` for any other name."""
    groups = {
        task_group_name(embodiment, task, variant): (embodiment, task, variant)
        for embodiment, tasks in SIMULATED.items()
        for task in tasks
        for variant in VARIANTS
    }
    if name not in groups:
        raise ValueError(
            f"task group {name!r} does not name an EgoX embodiment, task and variant (e.g. 'xarm7_sort_id'); "
            "evaluations with lerobot_egox installed report them so (re-run lerobot-eval --env.type=egox)"
        )
    return groups[name]


@EnvConfig.register_subclass("egox")
@dataclass
class EgoXEnvConfig(EnvConfig):
    """An EgoX MuJoCo task: one embodiment, one task (``sort`` or ``scoop``), one variant (``id`` or ``ood``).

    Observations follow the EgoX layout: ``pixels/main`` (egocentric RGB), ``agent_pos`` (``observation.state``),
    ``state_mask``, ``action_mask`` and ``embodiment_id``; actions are EgoX ``action`` vectors.
    ``episode_length`` 0 means the task's default length.
    """

    embodiment: str = "xarm7"
    task: str | None = "sort"
    variant: str = "id"
    image_size: tuple[int, int] = layout.DEFAULT_IMAGE_SIZE
    episode_length: int = 0
    fps: int = layout.FPS
    render_mode: str = "rgb_array"
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "pixels/main": f"{OBS_IMAGES}.main",
            "state_mask": layout.STATE_MASK_KEY,
            "action_mask": layout.ACTION_MASK_KEY,
            "embodiment_id": layout.EMBODIMENT_ID_KEY,
        }
    )

    def __post_init__(self) -> None:
        for what, value, known in (
            ("embodiment", self.embodiment, tuple(registration.EMBODIMENTS)),
            ("task", self.task, tuple(registration.TASKS)),
            ("variant", self.variant, VARIANTS),
        ):
            if value not in known:
                raise ValueError(f"env.{what}={value!r} is not one of {list(known)}")
        if self.task not in SIMULATED[self.embodiment]:
            simulated = list(SIMULATED[self.embodiment])
            raise ValueError(f"env.task={self.task!r} is not simulated for {self.embodiment}; it has {simulated}")
        if self.fps != layout.FPS:
            raise ValueError(f"env.fps must be the EgoX fps {layout.FPS}, got {self.fps}")
        height, width = (int(v) for v in self.image_size)
        self.image_size = (height, width)
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(layout.ACTION.size,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(layout.STATE.size,)),
            "pixels/main": PolicyFeature(type=FeatureType.VISUAL, shape=(height, width, 3)),
            "state_mask": PolicyFeature(type=FeatureType.STATE, shape=(layout.STATE.size,)),
            "action_mask": PolicyFeature(type=FeatureType.STATE, shape=(layout.ACTION.size,)),
            "embodiment_id": PolicyFeature(type=FeatureType.STATE, shape=(1,)),
        }

    @property
    def gym_id(self) -> str:
        return gym_id(self.embodiment, self.task, self.variant)

    @property
    def gym_kwargs(self) -> dict:
        kwargs = {"image_size": self.image_size, "render_mode": self.render_mode}
        if self.episode_length:
            kwargs["max_episode_steps"] = self.episode_length
        return kwargs

    @property
    def task_group(self) -> str:
        return task_group_name(self.embodiment, self.task, self.variant)

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """The vector env ``lerobot-eval`` runs, reported under the task group that names embodiment, task and
        variant (``xarm7_sort_id``) instead of the env type, so ``eval_info.json`` and the video folders say what ran.

        Each sub-env freezes once its episode ends (LeRobot's ``FreezeAfterEpisodeEnd`` under ``NEXT_STEP``
        autoreset, as LeRobot's own benchmark envs are built): LeRobot 0.6.1's rollout counts one step past an
        episode's end into its metrics, which under ``EnvConfig``'s default ``SAME_STEP`` autoreset is the first step
        of a new, unseeded episode, so a success's ``sum_reward`` took in that step's reward. Frozen, that step
        replays the terminal transition with reward 0, and a sub-env that has finished costs nothing while the
        batch's others go on."""
        make_one = partial(make_egox_env, self.gym_id, self.gym_kwargs, self.disable_env_checker)
        env_fns = [freeze_after_episode_end(make_one) for _ in range(n_envs)]
        autoreset = gym.vector.AutoresetMode.NEXT_STEP
        if use_async_envs and n_envs > 1:
            vec = gym.vector.AsyncVectorEnv(env_fns, context="forkserver", autoreset_mode=autoreset)
        else:
            vec = gym.vector.SyncVectorEnv(env_fns, autoreset_mode=autoreset)
        return {self.task_group: {0: vec}}


def make_egox_env(env_id: str, kwargs: dict, disable_env_checker: bool) -> gym.Env:
    """One EgoX env as ``EnvConfig`` makes it (a module-level function, so that a worker process imports the
    registration before it makes one)."""
    return gym.make(env_id, disable_env_checker=disable_env_checker, **kwargs)
