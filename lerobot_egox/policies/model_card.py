"""The hub card of an MXT+ / MXT policy: how to install the plugin, evaluate in the EgoX envs and finetune, which
embodiments and statistics the checkpoint covers, its training dataset, metrics and settings.

``MXTPlusPolicy.generate_model_card`` (called by LeRobot's ``push_model_to_hub``, e.g. at the end of
``lerobot-train --policy.repo_id=...``) returns this card instead of LeRobot's generic one, whose run command
(``lerobot-rollout --robot.type=...``) does not apply to EgoX policies.
"""

from __future__ import annotations

from importlib.resources import files
from typing import TYPE_CHECKING, Any

from huggingface_hub import ModelCard, ModelCardData
from lerobot.__version__ import __version__ as lerobot_version

import lerobot_egox
from lerobot_egox import layout
from lerobot_egox.embodiments import get_embodiment
from lerobot_egox.envs.configuration_egox import EgoXEnvConfig, task_group_name
from lerobot_egox.envs.registration import SIMULATED, VARIANTS
from lerobot_egox.statistics import embodiments_in_stats, frame_count

if TYPE_CHECKING:
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.pretrained import PreTrainedPolicy

TEMPLATE = "model_card_template.md"
EGOX_TAGS = ("egox", "egocentric", "cross-embodiment")
POLICY_PATH_PLACEHOLDER = "<hf_user>/<policy_repo_id>"
TITLES = {"mxt_plus": "MXT+", "mxt": "MXT"}
DESCRIPTIONS = {
    "mxt_plus": (
        "MXT+ is a Modularized Cross-Embodiment Transformer with Embodiment Dreaming: per-embodiment tokenizers and "
        "action experts around one shared trunk, trained to also predict the embodiment's future latents (dreaming is "
        "training-only; inference costs the same as MXT)."
    ),
    "mxt": (
        "MXT is a Modularized Cross-Embodiment Transformer: per-embodiment tokenizers and action experts around one "
        "shared trunk (MXT+ without embodiment dreaming)."
    ),
}


def _embodiment_rows(policy: PreTrainedPolicy, dataset_stats: dict) -> list[dict[str, Any]]:
    in_dataset = set(embodiments_in_stats(dataset_stats))
    rows = []
    for name in policy.config.embodiments:
        spec = get_embodiment(name)
        rows.append(
            {
                "name": name,
                "id": spec.id,
                "has_stats": bool(policy.embodiment_modules[name].normalizer.has_stats),
                "frames": frame_count(dataset_stats, name) if name in in_dataset else None,
                "tasks": list(SIMULATED.get(name, ())),
            }
        )
    return rows


def _example_env(cfg: TrainPipelineConfig | None, embodiments: list[dict[str, Any]]) -> dict[str, str] | None:
    """The env of the evaluation command: the training run's egox env, else the first simulated embodiment's first
    task in distribution."""
    env = getattr(cfg, "env", None)
    if isinstance(env, EgoXEnvConfig):
        embodiment, task, variant = env.embodiment, env.task, env.variant
    else:
        simulated = [e for e in embodiments if e["tasks"]]
        if not simulated:
            return None
        embodiment, task, variant = simulated[0]["name"], simulated[0]["tasks"][0], VARIANTS[0]
    return {
        "embodiment": embodiment,
        "task": task,
        "variant": variant,
        "group": task_group_name(embodiment, task, variant),
    }


def _model_settings(config: Any) -> list[tuple[str, Any]]:
    settings = [
        ("policy type", f"`{config.type}`"),
        ("preset", config.preset),
        ("image backbone", config.image_backbone),
        ("width / heads", f"{config.dim_model} / {config.n_heads}"),
        ("encoder / decoder layers", f"{config.n_encoder_layers} / {config.n_decoder_layers}"),
        ("action chunk / steps executed", f"{config.chunk_size} / {config.n_action_steps}"),
    ]
    if config.dreaming:
        settings.append(("dreaming", f"{config.dream_target} targets at offsets {list(config.dream_offsets)}"))
    return settings


def policy_model_card(
    policy: PreTrainedPolicy,
    dataset_repo_id: str,
    license: str | None,
    tags: list[str] | None,
    cfg: TrainPipelineConfig | None = None,
    dataset_meta: LeRobotDatasetMetadata | None = None,
) -> ModelCard:
    """The rendered card of an MXT+ / MXT ``policy`` (arguments as LeRobot's ``generate_model_card``); nothing is
    sent anywhere (``ModelCard.validate`` asks the hub)."""
    config = policy.config
    model_type = config.type
    dataset_stats = dataset_meta.stats if dataset_meta is not None and dataset_meta.stats else {}
    embodiments = _embodiment_rows(policy, dataset_stats)
    card_data = ModelCardData(
        license=license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(
            {
                *(tags or []),
                "robotics",
                "lerobot",
                model_type,
                *EGOX_TAGS,
                *(f"embodiment:{e['name']}" for e in embodiments),
            }
        ),
        model_name=model_type,
        datasets=dataset_repo_id,
    )
    training = None
    if cfg is not None:
        optimizer = getattr(cfg, "optimizer", None)
        training = {
            "steps": cfg.steps,
            "batch_size": cfg.batch_size,
            "seed": cfg.seed,
            "optimizer": getattr(optimizer, "type", None),
            "lr": getattr(optimizer, "lr", None),
        }
    dataset = None
    if dataset_meta is not None:
        dataset = {
            "repo_id": dataset_meta.repo_id,
            "episodes": dataset_meta.total_episodes,
            "frames": dataset_meta.total_frames,
            "fps": dataset_meta.fps,
            "tasks": [str(task) for task in dataset_meta.tasks.index] if dataset_meta.tasks is not None else [],
        }
    names = ", ".join(e["name"] for e in embodiments)
    template = files("lerobot_egox.policies").joinpath(TEMPLATE).read_text(encoding="utf-8")
    return ModelCard.from_template(
        card_data,
        template_str=template,
        title=f"{TITLES.get(model_type, model_type)} policy for EgoX ({names})",
        description=DESCRIPTIONS.get(model_type, ""),
        model_type=model_type,
        distribution=lerobot_egox.DISTRIBUTION,
        policy_path=config.repo_id or POLICY_PATH_PLACEHOLDER,
        embodiments=embodiments,
        example=_example_env(cfg, embodiments),
        dataset=dataset,
        training=training,
        model_settings=_model_settings(config),
        lerobot_version=lerobot_version,
        plugin_version=lerobot_egox.__version__,
        chunk_size=config.chunk_size,
        image_key=layout.IMAGE_KEY,
        state_key=layout.STATE_KEY,
        action_key=layout.ACTION_KEY,
        state_mask_key=layout.STATE_MASK_KEY,
        action_mask_key=layout.ACTION_MASK_KEY,
        embodiment_key=layout.EMBODIMENT_ID_KEY,
    )
