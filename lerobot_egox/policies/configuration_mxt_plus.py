"""Configurations of MXT+ (``--policy.type=mxt_plus``) and its no-dreaming ablation MXT (``--policy.type=mxt``).

Model sizes come from a preset: ``small`` (a from-scratch CNN with a 6x6 grid at 96x96 and a 64-wide trunk that
train fast on a laptop CPU), ``medium`` (a 12x12 image grid at 96x96 and a 128-wide trunk, for the harder tasks on
CPU) and ``paper`` (a ResNet18-class backbone with a 6x6 grid at 96x96, width 192, 4 + 4 layers, for a GPU). Any
size field set explicitly overrides the preset.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import CosineAnnealingWithWarmupSchedulerConfig

from lerobot_egox import layout
from lerobot_egox.embodiments import EMBODIMENTS, RETARGET_HANDS

PRESETS: dict[str, dict[str, int | str]] = {
    "small": {
        "image_backbone": "small_cnn",
        "dim_model": 64,
        "n_heads": 4,
        "dim_feedforward": 128,
        "n_encoder_layers": 2,
        "n_decoder_layers": 2,
        "n_image_tokens": 4,
        "n_state_tokens": 1,
        "n_output_tokens": 4,
        "expert_hidden_dim": 256,
    },
    "medium": {
        "image_backbone": "small_cnn_fine",
        "dim_model": 128,
        "n_heads": 8,
        "dim_feedforward": 256,
        "n_encoder_layers": 3,
        "n_decoder_layers": 3,
        "n_image_tokens": 8,
        "n_state_tokens": 1,
        "n_output_tokens": 8,
        "expert_hidden_dim": 256,
    },
    "paper": {
        "image_backbone": "resnet18",
        "dim_model": 192,
        "n_heads": 8,
        "dim_feedforward": 768,
        "n_encoder_layers": 4,
        "n_decoder_layers": 4,
        "n_image_tokens": 16,
        "n_state_tokens": 4,
        "n_output_tokens": 16,
        "expert_hidden_dim": 512,
    },
}
# small_cnn: stride 16 (6x6 at 96x96); small_cnn_fine: stride 8 (12x12); resnet18: ResNet18 up to layer3, stride 16.
IMAGE_BACKBONES = ("small_cnn", "small_cnn_fine", "resnet18")
IMAGE_AUGMENTATIONS = ("none", "random_shift")
DREAM_IMAGE_SOURCE = "image"
DREAM_STATE_SOURCES = ("robot_joints", "ee_joints")
DREAM_TARGETS = ("latent", "state")
DREAM_OFFSET_SAMPLINGS = ("all", "one")
MISSING_MODALITY_MODES = ("mask", "placeholder")
ACTION_FRAMES = ("absolute", "chunk_relative")
ACTION_HEADS = ("l1", "flow")
LR_SCHEDULES = ("constant", "cosine")
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
EGOX_INPUTS = (layout.STATE_KEY, layout.STATE_MASK_KEY, layout.ACTION_MASK_KEY, layout.EMBODIMENT_ID_KEY)


@PreTrainedConfig.register_subclass("mxt_plus")
@dataclass
class MXTPlusConfig(PreTrainedConfig):
    """MXT+: per-(embodiment, modality) tokenizers, a shared encoder-decoder trunk, per-(embodiment, action modality)
    MLP experts, and embodiment dreaming (future embodiment latents supervised by EMA teachers).

    ``embodiments`` is filled from the training dataset's per-embodiment statistics; finetuning on a dataset with a
    new embodiment appends it (fresh tokenizers and experts). ``missing_modality`` chooses how a missing observation
    modality enters the trunk: excluded by a boolean attention mask, or replaced by a learned placeholder token.
    ``dream_target`` is ``latent`` (cosine + beta * smooth-L1 of norms against centred EMA teacher latents) or
    ``state`` (smooth-L1 against the future normalised joint state).

    Loss (docs/mxt_plus.md, "Loss weighting"): a sample's action loss is the weighted mean, over the action slots
    valid in that sample, of each slot's masked L1 (``action_loss_weights`` maps a slot name ``right_ee_pose`` or
    ``<embodiment>.<slot>`` to its weight, default 1), so its scale does not grow with an embodiment's number of
    slots; the dreaming loss is added with ``dream_loss_weight`` (per embodiment: ``dream_loss_weights``). The batch
    loss is the mean over samples of each sample's action loss weighted by its embodiment's mixture weight (sum of
    weight times loss over sum of weights), plus that mean of the dreaming losses over the samples with a valid dream
    offset; the mixture weight is proportional to
    ``frames_e ** -mixture_balance`` and averaging 1 over the training dataset's frames: ``mixture_balance`` 0 weighs
    every frame alike (LeRobot samples frames uniformly), 1 weighs every embodiment alike whatever its number of
    frames. ``embodiment_loss_weights`` multiplies on top.
    """

    # Observation frames per sample; MXT+ reads one.
    n_obs_steps: int = 1
    # Actions predicted per query, at the EgoX fps.
    chunk_size: int = 30
    # Actions of each predicted chunk executed before the policy is queried again.
    n_action_steps: int = 10
    # ACT's temporal ensembling weight (query every step, n_action_steps=1); null executes chunks.
    temporal_ensemble_coeff: float | None = None

    # LeRobot's normaliser: images by mean/std; state and action pass through, since the policy normalises them per
    # embodiment over valid dimensions only.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    # Size preset: small (fast on CPU), medium (12x12 image grid, width 128) or paper (ResNet18 to layer3, width
    # 192); the size fields below left unset take its values.
    preset: str = "small"
    # Image backbone, trained from scratch: small_cnn (6x6 grid at 96x96), small_cnn_fine (12x12) or resnet18;
    # unset: the preset's.
    image_backbone: str | None = None
    # Token width of tokenizers, trunk and latents; unset: the preset's.
    dim_model: int | None = None
    # Attention heads of aggregators and trunk; unset: the preset's.
    n_heads: int | None = None
    # Hidden width of the trunk's feed-forward layers; unset: the preset's.
    dim_feedforward: int | None = None
    # Transformer encoder layers of the trunk; unset: the preset's.
    n_encoder_layers: int | None = None
    # Transformer decoder layers of the trunk; unset: the preset's.
    n_decoder_layers: int | None = None
    # Tokens the image tokenizer aggregates the feature map into; unset: the preset's.
    n_image_tokens: int | None = None
    # Tokens each state-slot tokenizer aggregates its dimensions into; unset: the preset's.
    n_state_tokens: int | None = None
    # Trunk output tokens, read by every action and dreaming expert; unset: the preset's.
    n_output_tokens: int | None = None
    # Hidden width of the MLP action and dreaming experts; unset: the preset's.
    expert_hidden_dim: int | None = None
    # Dropout of attention and feed-forward layers.
    dropout: float = 0.1
    # Training-only image augmentation: random_shift pads by random_shift_pixels (edge replicate) and crops back at a
    # random integer offset per sample (DrQ); none turns it off; inference never augments.
    image_augmentation: str = "random_shift"
    # Largest shift of random_shift, in pixels per axis.
    random_shift_pixels: int = 4
    # How a missing observation modality enters the trunk: mask excludes its tokens by a boolean attention mask,
    # placeholder replaces them by a learned token.
    missing_modality: str = "mask"
    # Whether the embodiment latent of A_e enters the trunk as a token; latent dreaming needs it.
    embodiment_token: bool = True

    # Frame of the EE-pose action targets: absolute (the current F_u, as stored) or chunk_relative (each step relative
    # to the end effector at the chunk's first frame, EgoScale's (W_0)^-1 W_t; policies/action_frames.py).
    action_frame: str = "absolute"
    # Action experts: l1 (an MLP per slot predicting the chunk, L1 loss) or flow (a conditional flow-matching MLP per
    # slot, sampled from noise; policies/flow_head.py).
    action_head: str = "l1"
    # Euler integration steps from noise to a chunk at inference with action_head=flow.
    flow_steps: int = 10

    # Embodiments with tokenizers and experts; filled from the training dataset's per-embodiment statistics, and
    # extended when finetuning on a dataset with a new embodiment.
    embodiments: list[str] = field(default_factory=list)
    # Action loss weight per slot, keyed by slot (right_ee_pose) or <embodiment>.<slot>; unlisted slots weigh 1.
    action_loss_weights: dict[str, float] = field(default_factory=dict)
    # Balance of the training mixture across embodiments: 0 weighs every frame alike, 1 every embodiment alike
    # whatever its number of frames.
    mixture_balance: float = 1.0
    # Loss weight per embodiment, multiplying the mixture weight; unlisted embodiments weigh 1.
    embodiment_loss_weights: dict[str, float] = field(default_factory=dict)
    # The robot (g1, xarm7) whose ee_joints tokenizer also reads the human's ee_joints: its fingertips retargeted to
    # that robot's hand (egox-convert / egox-collect --retarget_hand), normalised with the robot's statistics, so that
    # one joint angle is one input whoever made it; the training data must hold that robot's episodes too. null: the
    # human's ee_joints are not read.
    human_hand_tokenizer: str | None = None

    # Embodiment dreaming: predict future embodiment latents from the trunk output.
    dreaming: bool = True
    # Future frame offsets K whose embodiment latents the dreaming expert predicts.
    dream_offsets: list[int] = field(default_factory=lambda: [5, 10])
    # Offsets supervised per training sample: all (every offset with a future frame) or one (one of those, drawn
    # uniformly per sample and step: the same expected loss for about 1/K of the teacher's cost); evaluation and
    # validation losses use all.
    dream_offset_sampling: str = "all"
    # What A_e reads: image, robot_joints, ee_joints.
    dream_sources: list[str] = field(default_factory=lambda: [DREAM_IMAGE_SOURCE, *DREAM_STATE_SOURCES])
    # latent: centred EMA-teacher latents of A_e; state: the future normalised joint state.
    dream_target: str = "latent"
    # Weight lambda_dream of the dreaming loss.
    dream_loss_weight: float = 0.5
    # Per-embodiment dreaming loss weights, overriding dream_loss_weight for those embodiments.
    dream_loss_weights: dict[str, float] = field(default_factory=dict)
    # Weight beta of the smooth-L1 between predicted and target latent norms in the dreaming loss.
    dream_beta: float = 0.1
    # Momentum of the running mean of the teacher's latents subtracted from the targets (as DINO centres its
    # teacher), so the cosine compares what differs between frames.
    dream_center_momentum: float = 0.9
    # EMA teacher decay alpha: teacher <- alpha * teacher + (1 - alpha) * student after each step.
    ema_decay: float = 0.99
    # On a CPU, the EMA teachers compute a training step's dreaming targets on a second thread while the student's
    # tokenizers and trunk run (the same computation, lerobot_egox.policies.teacher_thread); false: inline.
    dream_teacher_thread: bool = True

    # AdamW learning rate of the policy's training preset.
    optimizer_lr: float = 3e-4
    # AdamW weight decay of the policy's training preset.
    optimizer_weight_decay: float = 1e-4
    # Gradient-norm clip of the policy's training preset.
    optimizer_grad_clip_norm: float = 10.0
    # Learning-rate schedule of the training preset: "constant", or "cosine" (linear warmup, then cosine annealing
    # to zero at lerobot-train's --steps).
    lr_schedule: str = "constant"
    # Steps of linear warmup of the "cosine" schedule.
    lr_warmup_steps: int = 500

    # torch.compile the per-embodiment tokenizers, trunk and experts (LeRobot's compile_model): the first calls of
    # each input shape compile (about a minute on a 2-core CPU), later ones run with fewer, fused kernels.
    compile_model: bool = False
    # torch.compile mode used with compile_model.
    compile_mode: str = "default"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; choose one of {sorted(PRESETS)}")
        for name, value in PRESETS[self.preset].items():
            if getattr(self, name) is None:
                setattr(self, name, value)
        if self.image_backbone not in IMAGE_BACKBONES:
            raise ValueError(f"image_backbone must be one of {IMAGE_BACKBONES}, got {self.image_backbone!r}")
        if self.dim_model % self.n_heads:
            raise ValueError(f"dim_model {self.dim_model} must be divisible by n_heads {self.n_heads}")
        if self.missing_modality not in MISSING_MODALITY_MODES:
            raise ValueError(f"missing_modality must be one of {MISSING_MODALITY_MODES}, got {self.missing_modality!r}")
        if self.action_frame not in ACTION_FRAMES:
            raise ValueError(f"action_frame must be one of {ACTION_FRAMES}, got {self.action_frame!r}")
        if self.action_head not in ACTION_HEADS:
            raise ValueError(f"action_head must be one of {ACTION_HEADS}, got {self.action_head!r}")
        if self.flow_steps < 1:
            raise ValueError(f"flow_steps must be >= 1, got {self.flow_steps}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if self.lr_warmup_steps < 0:
            raise ValueError(f"lr_warmup_steps must be >= 0, got {self.lr_warmup_steps}")
        if self.compile_mode not in COMPILE_MODES:
            raise ValueError(f"compile_mode must be one of {COMPILE_MODES}, got {self.compile_mode!r}")
        if self.n_obs_steps != 1:
            raise ValueError(f"MXT+ uses one observation step; got n_obs_steps={self.n_obs_steps}")
        if self.image_augmentation not in IMAGE_AUGMENTATIONS:
            raise ValueError(
                f"image_augmentation must be one of {IMAGE_AUGMENTATIONS}, got {self.image_augmentation!r}"
            )
        if self.random_shift_pixels < 0:
            raise ValueError(f"random_shift_pixels must be >= 0, got {self.random_shift_pixels}")
        if not 0.0 <= self.mixture_balance <= 1.0:
            raise ValueError(f"mixture_balance must be in [0, 1], got {self.mixture_balance}")
        if set(self.embodiment_loss_weights) - set(EMBODIMENTS):
            raise ValueError(f"embodiment_loss_weights keys must be embodiments of {sorted(EMBODIMENTS)}")
        if self.n_action_steps > self.chunk_size:
            raise ValueError(f"n_action_steps {self.n_action_steps} exceeds chunk_size {self.chunk_size}")
        if self.temporal_ensemble_coeff is not None and self.n_action_steps > 1:
            raise ValueError("temporal ensembling queries the policy every step: set --policy.n_action_steps=1")
        if self.human_hand_tokenizer is not None and self.human_hand_tokenizer not in RETARGET_HANDS:
            raise ValueError(
                f"human_hand_tokenizer must be a robot hand that human data is retargeted to, one of "
                f"{list(RETARGET_HANDS)}; got {self.human_hand_tokenizer!r}"
            )
        unknown = set(self.embodiments) - set(EMBODIMENTS)
        if unknown:
            raise ValueError(f"embodiments {sorted(unknown)} are not in the registry {sorted(EMBODIMENTS)}")
        if self.dreaming:
            self._validate_dreaming()

    def _validate_dreaming(self) -> None:
        offsets = list(self.dream_offsets)
        if not offsets or any(k <= 0 for k in offsets) or sorted(set(offsets)) != offsets:
            raise ValueError(f"dream_offsets must be increasing positive frame offsets, got {offsets}")
        allowed = (DREAM_IMAGE_SOURCE, *DREAM_STATE_SOURCES)
        if not self.dream_sources or set(self.dream_sources) - set(allowed):
            raise ValueError(f"dream_sources must be a non-empty subset of {allowed}, got {self.dream_sources}")
        if self.dream_offset_sampling not in DREAM_OFFSET_SAMPLINGS:
            raise ValueError(
                f"dream_offset_sampling must be one of {DREAM_OFFSET_SAMPLINGS}, got {self.dream_offset_sampling!r}"
            )
        if self.dream_target not in DREAM_TARGETS:
            raise ValueError(f"dream_target must be one of {DREAM_TARGETS}, got {self.dream_target!r}")
        if set(self.dream_loss_weights) - set(EMBODIMENTS):
            raise ValueError(f"dream_loss_weights keys must be embodiments of {sorted(EMBODIMENTS)}")
        if self.dream_target == "state" and not set(self.dream_sources) & set(DREAM_STATE_SOURCES):
            raise ValueError(
                f"dream_target=state dreams the future joint state of dream_sources' joint slots "
                f"{list(DREAM_STATE_SOURCES)}, and {self.dream_sources} has none, so no embodiment would dream; add "
                "one, or use --policy.dream_target=latent"
            )
        if self.dream_target == "latent" and not self.embodiment_token:
            raise ValueError(
                "latent dreaming needs embodiment_token=true: the student embodiment tokenizer A_e, whose EMA copy "
                "makes the targets, is trained through its token in the trunk, and would otherwise stay at its "
                "initialisation. Use --policy.dream_target=state or keep --policy.embodiment_token=true"
            )
        if not 0.0 <= self.dream_center_momentum < 1.0:
            raise ValueError(f"dream_center_momentum must be in [0, 1), got {self.dream_center_momentum}")
        if not 0.0 < self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in (0, 1), got {self.ema_decay}")

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay, grad_clip_norm=self.optimizer_grad_clip_norm
        )

    def get_scheduler_preset(self) -> CosineAnnealingWithWarmupSchedulerConfig | None:
        if self.lr_schedule == "cosine":
            return CosineAnnealingWithWarmupSchedulerConfig(num_warmup_steps=self.lr_warmup_steps)
        return None

    def validate_features(self) -> None:
        """Check that the inputs are an EgoX dataset's; say what to do otherwise."""
        inputs = self.input_features or {}
        missing = [key for key in EGOX_INPUTS if key not in inputs]
        if layout.IMAGE_KEY not in inputs:
            missing.append(layout.IMAGE_KEY)
        if missing:
            raise ValueError(
                f"{self.type} needs an EgoX dataset; the input features lack {missing} (have {sorted(inputs)}). "
                "Convert the data with egox-convert or write it with lerobot_egox.dataset_writer.EgoXDatasetWriter."
            )
        if inputs[layout.IMAGE_KEY].type is not FeatureType.VISUAL:
            raise ValueError(f"{layout.IMAGE_KEY} must be a visual feature, got {inputs[layout.IMAGE_KEY].type}")
        for key, size in ((layout.STATE_KEY, layout.STATE.size), (layout.STATE_MASK_KEY, layout.STATE.size)):
            if tuple(inputs[key].shape) != (size,):
                raise ValueError(f"{key} has shape {tuple(inputs[key].shape)}, the EgoX layout needs ({size},)")
        action = (self.output_features or {}).get(layout.ACTION_KEY)
        if action is None or tuple(action.shape) != (layout.ACTION.size,):
            raise ValueError(
                f"{self.type} needs the EgoX output feature {layout.ACTION_KEY!r} of shape ({layout.ACTION.size},); "
                f"got {action}"
            )

    @property
    def observation_delta_indices(self) -> list[int] | None:
        """With dreaming, observations are also loaded at every dream offset (padding marks episode ends)."""
        return [0, *self.dream_offsets] if self.dreaming else None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None


@PreTrainedConfig.register_subclass("mxt")
@dataclass
class MXTConfig(MXTPlusConfig):
    """MXT: the same model as MXT+ without embodiment dreaming (no dream experts, no EMA teachers, no future
    observations loaded)."""

    # MXT never dreams; use --policy.type=mxt_plus for dreaming.
    dreaming: bool = False

    def __post_init__(self) -> None:
        if self.dreaming:
            raise ValueError("mxt is MXT+ without dreaming; use --policy.type=mxt_plus to train with dreaming")
        super().__post_init__()
