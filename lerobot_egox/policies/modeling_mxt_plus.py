"""MXT+ (and MXT) as LeRobot policies.

Per embodiment ``e`` the policy owns (in ``self.embodiment_modules[e]``):

- an image tokenizer: visual backbone (trained from scratch) -> per-location features -> cross-attention
  aggregation to ``n_image_tokens`` tokens;
- one tokenizer per state slot the embodiment has: a per-dimension MLP (each dimension's value becomes a feature
  vector, plus a learned dimension embedding) -> cross-attention aggregation to ``n_state_tokens`` tokens, with
  masked dimensions excluded by a boolean key-padding mask, all slots in one batched call
  (``lerobot_egox.policies.slot_tokenizers``; the human's ``ee_joints``, retargeted to a robot hand, are read by
  that robot's tokenizer with ``human_hand_tokenizer``, ``lerobot_egox.policies.human_hand``);
- the embodiment tokenizer ``A_e``: the dreaming sources' features (the image feature map pooled to a grid,
  ``robot_joints``, ``ee_joints``), each flattened and projected by its own linear map, summed, then an MLP: one
  embodiment latent, which also enters the trunk as a token;
- one MLP action expert per action slot, predicting every step of the chunk (``action_head=flow``: a
  flow-matching expert sampling it, ``lerobot_egox.policies.flow_head``);
- with dreaming, a dreaming expert predicting one latent per offset in K, and EMA teachers of the dreaming
  sources' encoders and of ``A_e`` (``self.teachers[e]``) that give the stop-gradient targets.

All embodiments share one encoder-decoder trunk with a fixed set of output tokens. A batch that mixes embodiments
is grouped by embodiment for the tokenizers and experts and runs the trunk once. States and actions are
normalised per embodiment over valid dimensions (``lerobot_egox.statistics.valid_stats``); the policy returns
unnormalised actions. The action loss counts, at chunk step ``s``, the dimensions valid in the action mask of frame
``index + s``, read from the training dataset's files (``lerobot_egox.policies.action_masks``). With
``action_frame=chunk_relative`` the EE-pose actions are trained relative to the chunk's first frame, with their own
statistics, and made absolute again at inference (``lerobot_egox.policies.action_frames``).
"""

from __future__ import annotations

import copy
import logging
import math
import types
from collections import deque
from concurrent.futures import Future
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from huggingface_hub import ModelCard
from lerobot.policies.act.modeling_act import ACTTemporalEnsembler
from lerobot.policies.pretrained import PreTrainedPolicy
from safetensors import safe_open
from torch import Tensor, nn
from torch.utils._foreach_utils import _get_fused_kernels_supported_devices

from lerobot_egox import layout
from lerobot_egox.egox_meta import read_data_tables
from lerobot_egox.embodiments import HUMAN, EmbodimentSpec, embodiment_by_id, get_embodiment
from lerobot_egox.policies.action_frames import ChunkFrame, chunk_relative_stats
from lerobot_egox.policies.action_masks import ChunkActionMasks
from lerobot_egox.policies.configuration_mxt_plus import (
    DREAM_IMAGE_SOURCE,
    DREAM_STATE_SOURCES,
    MXTConfig,
    MXTPlusConfig,
)
from lerobot_egox.policies.flow_head import FlowMatchingExpert
from lerobot_egox.policies.human_hand import check_human_hand
from lerobot_egox.policies.model_card import policy_model_card
from lerobot_egox.policies.slot_tokenizers import SlotTokenizers
from lerobot_egox.policies.teacher_thread import awaited_on_error, finished, run_in_background
from lerobot_egox.policies.token_group import TokenGroup
from lerobot_egox.statistics import embodiment_stats, embodiments_in_stats, frame_count, valid_stats

logger = logging.getLogger(__name__)

IMAGE_PAD_KEY = f"{layout.IMAGE_KEY}_is_pad"
STATE_PAD_KEY = f"{layout.STATE_KEY}_is_pad"
ACTION_PAD_KEY = f"{layout.ACTION_KEY}_is_pad"
INDEX_KEY = "index"
HAND_JOINTS_SLOT = "ee_joints"  # the state slot of hand joints, which a human episode may carry retargeted
# What compile_model compiles: the per-embodiment tokenizers, trunk and experts; batch parsing (a host sync per
# batch) and the losses (boolean indexing, random draws) stay eager.
COMPILED_METHODS = ("_tokenize", "_trunk", "_predict")
# Compiled versions dynamo keeps per method and embodiment: training and inference, static and dynamic batch size.
COMPILED_VERSIONS_PER_EMBODIMENT = 4


class SmallCNN(nn.Module):
    """A small from-scratch convolutional backbone: a 4x4 patchify stem then two 3x3 conv blocks, both of stride 2
    (``stride=16``: a 6x6 grid at 96x96) or the last of stride 1 (``stride=8``: 12x12)."""

    def __init__(self, out_channels: int, stride: int = 16) -> None:
        super().__init__()
        if stride not in (8, 16):
            raise ValueError(f"SmallCNN stride must be 8 or 16, got {stride}")
        widths = (32, 64, out_channels)
        self.net = nn.Sequential(
            nn.Conv2d(3, widths[0], kernel_size=4, stride=4),
            nn.GroupNorm(8, widths[0]),
            nn.SiLU(),
            nn.Conv2d(widths[0], widths[1], kernel_size=3, stride=2, padding=1),
            nn.GroupNorm(8, widths[1]),
            nn.SiLU(),
            nn.Conv2d(widths[1], widths[2], kernel_size=3, stride=stride // 8, padding=1),
            nn.GroupNorm(8, widths[2]),
            nn.SiLU(),
        )
        self.out_channels = out_channels

    def forward(self, images: Tensor) -> Tensor:
        return self.net(images)


def _resnet18() -> nn.Module:
    """A ResNet18 up to ``layer3`` (stride 16: a 6x6 grid at 96x96, where the full network's stride 32 leaves 3x3),
    GroupNorm instead of BatchNorm, random init."""
    import torchvision

    net = torchvision.models.resnet18(weights=None, norm_layer=lambda c: nn.GroupNorm(32, c))
    body = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2, net.layer3)
    body.out_channels = 256
    return body


def _backbone(name: str, dim: int) -> nn.Module:
    if name == "small_cnn":
        return SmallCNN(dim, stride=16)
    if name == "small_cnn_fine":
        return SmallCNN(dim, stride=8)
    return _resnet18()


def random_shift(images: Tensor, pixels: int) -> Tensor:
    """DrQ's random shift: pad each image by ``pixels`` (edge replicate) and crop it back at a random integer
    offset in ``[-pixels, pixels]`` per sample and axis. (B, C, H, W) -> (B, C, H, W)."""
    if pixels == 0:
        return images
    b, _, h, w = images.shape
    padded = F.pad(images, (pixels, pixels, pixels, pixels), mode="replicate")
    shift = torch.randint(0, 2 * pixels + 1, (b, 2), device=images.device)
    # every crop of the padded image, as a view (B, C, 2 * pixels + 1, 2 * pixels + 1, H, W); indexing it copies
    # each sample's crop into a contiguous (B, C, H, W) tensor, the layout the CPU convolution and GroupNorm after it
    # are fastest on
    crops = padded.unfold(2, h, 1).unfold(3, w, 1)
    return crops[torch.arange(b, device=images.device), :, shift[:, 0], shift[:, 1]]


def sinusoidal_2d(height: int, width: int, dim: int) -> Tensor:
    """(height * width, dim) fixed 2D sine-cosine position features, row-major."""
    quarter = dim // 4
    freqs = torch.exp(-math.log(10000.0) * torch.arange(quarter) / max(quarter, 1))
    ys, xs = torch.meshgrid(torch.arange(height).float(), torch.arange(width).float(), indexing="ij")
    parts = [f(c.reshape(-1, 1) * freqs) for c in (ys, xs) for f in (torch.sin, torch.cos)]
    out = torch.cat(parts, dim=-1)
    return F.pad(out, (0, dim - out.shape[-1]))


class ImageEncoder(nn.Module):
    """Visual backbone -> a feature map of width ``dim`` (B, dim, h, w); :meth:`tokens` turns it into per-location
    features plus 2D position features (B, h * w, dim)."""

    def __init__(self, backbone: str, dim: int) -> None:
        super().__init__()
        self.backbone = _backbone(backbone, dim)
        self.proj = nn.Conv2d(self.backbone.out_channels, dim, kernel_size=1)
        self.dim = dim
        self._pos: dict[tuple[int, int], Tensor] = {}

    def forward(self, images: Tensor) -> Tensor:
        return self.proj(self.backbone(images))

    def tokens(self, feature_map: Tensor) -> Tensor:
        height, width = feature_map.shape[-2:]
        pos = self._pos.get((height, width))
        if pos is None or pos.device != feature_map.device:
            pos = sinusoidal_2d(height, width, self.dim).to(feature_map.device)
            self._pos[(height, width)] = pos
        return feature_map.flatten(2).transpose(1, 2) + pos.to(feature_map.dtype)


class TokenAggregator(nn.Module):
    """Cross-attention from ``n_queries`` learned queries to a feature sequence: (B, L, dim) -> (B, n_queries, dim).

    ``key_padding_mask`` is boolean, True where a feature is excluded; every row must keep at least one feature.
    """

    def __init__(self, dim: int, n_queries: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.queries = nn.Parameter(torch.randn(n_queries, dim) * 0.02)
        self.attn = nn.MultiheadAttention(dim, n_heads, dropout=dropout, batch_first=True)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, features: Tensor, key_padding_mask: Tensor | None = None) -> Tensor:
        queries = self.queries.unsqueeze(0).expand(features.shape[0], -1, -1)
        attended, _ = self.attn(queries, features, features, key_padding_mask=key_padding_mask, need_weights=False)
        tokens = self.norm1(queries + attended)
        return self.norm2(tokens + self.ffn(tokens))


DREAM_IMAGE_GRID = (4, 4)  # the image feature map is average-pooled to this grid before A_e reads it


class EmbodimentTokenizer(nn.Module):
    """``A_e``: maps the dreaming sources' encoded features directly to one embodiment latent (B, dim), with no
    pooling over output tokens and no normalisation of the latent.

    Each source is flattened with its position kept (the image feature map pooled to :data:`DREAM_IMAGE_GRID`, a
    joint slot's per-dimension features with invalid dimensions zeroed) and projected by its own linear map, whose
    per-position weights play the role of the positional features ``r_m``; the projections are summed and an MLP
    gives the latent. A source with no valid dimension contributes what all-zero features would: its projection's
    bias, the same for every such sample.
    """

    def __init__(self, source_sizes: dict[str, int], dim: int) -> None:
        super().__init__()
        self.sources = list(source_sizes)
        self.proj = nn.ModuleDict({source: nn.Linear(size * dim, 2 * dim) for source, size in source_sizes.items()})
        self.out = nn.Sequential(nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(self, features: dict[str, tuple[Tensor, Tensor]]) -> Tensor:
        """``features``: source -> ``(feature map (B, dim, h, w), None)`` for the image, ``((B, size, dim) features,
        (B, size) bool valid)`` for a joint slot."""
        total = None
        for source in self.sources:
            feats, valid = features[source]
            if source == DREAM_IMAGE_SOURCE:
                flat = F.adaptive_avg_pool2d(feats, DREAM_IMAGE_GRID).flatten(1)
            else:
                flat = (feats * valid.unsqueeze(-1)).flatten(1)
            projected = self.proj[source](flat)
            total = projected if total is None else total + projected
        return self.out(total)


class LatentCenter(nn.Module):
    """A running mean of the teacher's latents (momentum ``m``), subtracted from the dreaming targets."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("initialised", torch.zeros((), dtype=torch.bool))

    @torch.no_grad()
    def update(self, latents: Tensor, momentum: float) -> None:
        """Move toward the mean of ``latents`` (N, dim); the first call takes it."""
        if latents.shape[0] == 0:
            return
        batch_mean = latents.mean(0)
        # torch.where, not a Python branch on the flag: no host synchronisation of its own.
        moved = momentum * self.mean + (1.0 - momentum) * batch_mean
        self.mean.copy_(torch.where(self.initialised, moved, batch_mean))
        self.initialised.fill_(True)


def _mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, out_dim)
    )


class EmbodimentNormalizer(nn.Module):
    """Per-embodiment valid-only mean/std of ``observation.state`` and ``action`` (buffers saved with the policy)."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("state_mean", torch.zeros(layout.STATE.size))
        self.register_buffer("state_std", torch.ones(layout.STATE.size))
        self.register_buffer("action_mean", torch.zeros(layout.ACTION.size))
        self.register_buffer("action_std", torch.ones(layout.ACTION.size))
        self.register_buffer("has_stats", torch.zeros((), dtype=torch.bool))

    def set_stats(self, stats: dict, embodiment: str) -> None:
        """Take ``embodiment``'s valid-only state and action statistics from a dataset's ``stats``."""
        for key, prefix in ((layout.STATE_KEY, "state"), (layout.ACTION_KEY, "action")):
            values = valid_stats(stats, key, embodiment)
            getattr(self, f"{prefix}_mean").copy_(torch.as_tensor(values["mean"]))
            getattr(self, f"{prefix}_std").copy_(torch.as_tensor(values["std"]))
        self.has_stats.fill_(True)

    def normalize_state(self, state: Tensor, mask: Tensor) -> Tensor:
        """Normalised ``observation.state`` (..., 105) with its masked dimensions 0."""
        return (state - self.state_mean) / self.state_std * mask


def _float_images(images: Tensor) -> Tensor:
    """Images in [0, 1]: uint8 frames divided by 255, float ones (LeRobot's) as they are."""
    return images.float() / 255.0 if images.dtype == torch.uint8 else images


class EmbodimentModules(nn.Module):
    """Every embodiment-specific part of MXT+ for one embodiment (see the module docstring)."""

    def __init__(self, spec: EmbodimentSpec, config: MXTPlusConfig) -> None:
        super().__init__()
        d, heads, drop = config.dim_model, config.n_heads, config.dropout
        self.state_slots = spec.slot_sizes(layout.STATE_KEY)
        self.action_slots = spec.slot_sizes(layout.ACTION_KEY)
        self.dream_sources = [DREAM_IMAGE_SOURCE] if DREAM_IMAGE_SOURCE in config.dream_sources else []
        self.dream_sources += [s for s in DREAM_STATE_SOURCES if s in config.dream_sources and s in self.state_slots]
        self.normalizer = EmbodimentNormalizer()
        self.image_encoder = ImageEncoder(config.image_backbone, d)
        self.image_aggregator = TokenAggregator(d, config.n_image_tokens, heads, drop)
        self.slot_tokenizers = SlotTokenizers(self.state_slots, d, config.n_state_tokens, heads, drop)
        # Latent dreaming requires the token (the config checks it): A_e is trained through it.
        use_latent = config.embodiment_token
        source_sizes = {
            source: math.prod(DREAM_IMAGE_GRID) if source == DREAM_IMAGE_SOURCE else self.state_slots[source]
            for source in self.dream_sources
        }
        self.embodiment_tokenizer = EmbodimentTokenizer(source_sizes, d) if use_latent and self.dream_sources else None
        # The latent enters the trunk as a token, at the scale of the other (layer-normed) tokens.
        self.embodiment_token_norm = nn.LayerNorm(d) if self.embodiment_tokenizer is not None else None
        trunk_out = config.n_output_tokens * d
        self.action_experts = nn.ModuleDict(
            {slot: _action_expert(config, size) for slot, size in self.action_slots.items()}
        )
        self.dream_expert = None
        if config.dreaming and self.dream_target_dim(config):
            out = len(config.dream_offsets) * self.dream_target_dim(config)
            self.dream_expert = _mlp(trunk_out, config.expert_hidden_dim, out)

    def dream_state_slots(self) -> list[str]:
        return [s for s in self.dream_sources if s != DREAM_IMAGE_SOURCE]

    def dream_target_dim(self, config: MXTPlusConfig) -> int:
        """Width of one dreamed target: the latent width, or the dreamed joint slots' dimensions in state mode."""
        if config.dream_target == "latent":
            return config.dim_model if self.embodiment_tokenizer is not None else 0
        return sum(self.state_slots[s] for s in self.dream_state_slots())

    def teacher_modules(self) -> nn.ModuleDict:
        """The student modules the EMA teacher copies: the image encoder and the state slots' encoders (every
        slot's, of which the teacher runs the dreaming sources'), and ``A_e``."""
        modules: dict[str, nn.Module] = {"embodiment_tokenizer": self.embodiment_tokenizer}
        if DREAM_IMAGE_SOURCE in self.dream_sources:
            modules["image_encoder"] = self.image_encoder
        if self.dream_state_slots():
            modules["slot_encoders"] = self.slot_tokenizers.encoders
        return nn.ModuleDict(modules)


def _action_expert(config: MXTPlusConfig, slot_size: int) -> nn.Module:
    """One action slot's expert: an MLP from the flattened trunk output to the chunk (``action_head=l1``), or a
    flow-matching expert whose call samples the chunk (``action_head=flow``)."""
    trunk_out, out = config.n_output_tokens * config.dim_model, config.chunk_size * slot_size
    if config.action_head == "flow":
        return FlowMatchingExpert(trunk_out, config.chunk_size, slot_size, config.expert_hidden_dim, config.flow_steps)
    return _mlp(trunk_out, config.expert_hidden_dim, out)


def _slot_sources(
    tokenizers: SlotTokenizers, slots: list[str], features: Tensor, valid: Tensor, index: list[int] | None = None
) -> dict[str, tuple[Tensor, Tensor]]:
    """The per-dimension features (n, size, dim) and validity (n, size) of ``slots`` from the stacked features of
    the slots at ``index`` of ``tokenizers`` (None: all of them), as ``A_e`` reads its joint sources."""
    out = {}
    for slot in slots:
        position = tokenizers.slots.index(slot)
        stacked = position if index is None else index.index(position)
        size = tokenizers.sizes[position]
        out[slot] = (features[:, stacked, :size], valid[:, stacked, :size])
    return out


def _slot(state: Tensor, mask: Tensor, slot: str, size: int) -> tuple[Tensor, Tensor]:
    """The leading ``size`` dims of a state slot, masked to 0, and their validity: ((..., size), (..., size) bool)."""
    start = layout.STATE.offsets[slot].start
    valid = mask[..., start : start + size] > 0
    return state[..., start : start + size] * valid, valid


class Trunk(nn.Module):
    """The shared encoder-decoder Transformer: (B, T, dim) tokens + (B, T) bool padding -> (B, n_output_tokens, dim)."""

    def __init__(self, config: MXTPlusConfig, n_tokens: int) -> None:
        super().__init__()
        d = config.dim_model
        self.token_pos = nn.Parameter(torch.randn(n_tokens, d) * 0.02)
        self.output_queries = nn.Parameter(torch.randn(config.n_output_tokens, d) * 0.02)

        def enc_layer() -> nn.TransformerEncoderLayer:
            return nn.TransformerEncoderLayer(
                d, config.n_heads, config.dim_feedforward, config.dropout, batch_first=True, norm_first=True
            )

        def dec_layer() -> nn.TransformerDecoderLayer:
            return nn.TransformerDecoderLayer(
                d, config.n_heads, config.dim_feedforward, config.dropout, batch_first=True, norm_first=True
            )

        self.encoder = nn.TransformerEncoder(
            enc_layer(), config.n_encoder_layers, norm=nn.LayerNorm(d), enable_nested_tensor=False
        )
        self.decoder = nn.TransformerDecoder(dec_layer(), config.n_decoder_layers, norm=nn.LayerNorm(d))

    def forward(self, tokens: Tensor, padding: Tensor) -> Tensor:
        memory = self.encoder(tokens + self.token_pos, src_key_padding_mask=padding)
        queries = self.output_queries.unsqueeze(0).expand(tokens.shape[0], -1, -1)
        return self.decoder(queries, memory, memory_key_padding_mask=padding)


def _current(value: Tensor, frame_ndim: int) -> Tensor:
    """Frame 0 of a batch that carries future frames (``(B, T, *frame)``), else the batch itself."""
    return value[:, 0] if value.ndim == frame_ndim + 2 else value


class MXTPlusPolicy(PreTrainedPolicy):
    """MXT+: modular cross-embodiment Transformer with embodiment dreaming (see the module docstring)."""

    config_class = MXTPlusConfig
    name = "mxt_plus"

    def __init__(
        self,
        config: MXTPlusConfig,
        dataset_stats: dict | None = None,
        dataset_meta: Any | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(config)
        config.validate_features()
        self.config = config
        dataset_stats = with_embodiment_stats(dataset_stats, dataset_meta)
        names = list(config.embodiments)
        names += [e for e in embodiments_in_stats(dataset_stats or {}) if e not in names]
        if not names:
            raise ValueError(
                "MXT+ needs at least one embodiment: build it from an EgoX dataset (its meta/stats.json has "
                "per-embodiment statistics; restore lost ones with `egox-validate --root DIR --repair`) or set "
                "--policy.embodiments"
            )
        config.embodiments = names
        if config.dreaming and dataset_meta is not None:
            self._check_offsets(dataset_meta)
        # The training dataset's per-frame action masks (not saved): masks the loss at every chunk step.
        self.chunk_action_masks = ChunkActionMasks.from_dataset(dataset_meta.root) if dataset_meta is not None else None
        self.specs = {name: get_embodiment(name) for name in names}
        # chunk_relative: each embodiment's EE-pose transform, and the statistics of its targets (from the files).
        self.chunk_frames = None
        self.chunk_relative_stats = None
        if config.action_frame == "chunk_relative":
            self.chunk_frames = {name: ChunkFrame(spec) for name, spec in self.specs.items()}
            if dataset_meta is not None:
                self.chunk_relative_stats = chunk_relative_stats(dataset_meta.root, config.chunk_size)
        self.embodiment_modules = nn.ModuleDict({name: EmbodimentModules(self.specs[name], config) for name in names})
        self.state_tokenizer_owners = self._state_tokenizer_owners()
        self.state_tokenizer_calls = self._state_tokenizer_calls()
        data_embodiments = embodiments_in_stats(dataset_stats or {})
        if dataset_meta is not None and HUMAN in data_embodiments:
            check_human_hand(dataset_meta.root, config.human_hand_tokenizer, data_embodiments)
        self.n_tokens_per_slot = config.n_state_tokens
        self.n_tokens = config.n_image_tokens + len(layout.STATE.slots) * config.n_state_tokens
        self.n_tokens += 1 if config.embodiment_token else 0
        self.placeholders = (
            nn.Parameter(torch.randn(self.n_tokens, config.dim_model) * 0.02)
            if config.missing_modality == "placeholder"
            else None
        )
        self.trunk = Trunk(config, self.n_tokens)
        self.teachers = nn.ModuleDict()
        if config.dreaming and config.dream_target == "latent":
            for name, modules in self.embodiment_modules.items():
                if modules.dream_expert is not None:
                    teacher = copy.deepcopy(modules.teacher_modules())
                    teacher.requires_grad_(False)
                    self.teachers[name] = teacher
        self.dream_centers = nn.ModuleDict({name: LatentCenter(config.dim_model) for name in self.teachers})
        # Per-embodiment loss weights balancing the training mixture (set from the training dataset's frame counts).
        self.mixture_weights: dict[str, float] = {}
        if dataset_stats is not None:
            self.set_embodiment_stats(dataset_stats)
        if config.compile_model:
            self._compile()
        self.reset()

    # ----- set-up -------------------------------------------------------------------------------------------------

    def _compile(self) -> None:
        """``torch.compile`` the methods of :data:`COMPILED_METHODS`. Dynamo compiles one version of each per
        embodiment (the modules differ) and grad mode, and keeps at most ``recompile_limit`` versions of a function
        per process (8 by default; more fall back to eager silently), so the limit is raised to what this policy
        needs: every embodiment compiled, also for a second policy of the same class in the process."""
        from torch._dynamo import config as dynamo_config

        needed = 2 * COMPILED_VERSIONS_PER_EMBODIMENT * len(self.config.embodiments)
        dynamo_config.recompile_limit = max(dynamo_config.recompile_limit, needed)
        for method in COMPILED_METHODS:
            # Bound as a method (not a closure over self), so that a deep copy of the policy runs its own modules.
            compiled = torch.compile(getattr(type(self), method), mode=self.config.compile_mode)
            setattr(self, method, types.MethodType(compiled, self))

    def _state_tokenizer_owners(self) -> dict[str, dict[str, str]]:
        """Embodiment -> state slot -> the embodiment whose tokenizer reads it: its own for the slots it has, and
        the ``human_hand_tokenizer`` robot's for the human's retargeted ``ee_joints``."""
        owners = {name: dict.fromkeys(mods.state_slots, name) for name, mods in self.embodiment_modules.items()}
        hand = self.config.human_hand_tokenizer
        if hand is None:
            return owners
        if HUMAN not in owners:
            logger.warning("--policy.human_hand_tokenizer=%s has no effect: the policy has no human embodiment", hand)
        elif hand not in owners:
            raise ValueError(
                f"--policy.human_hand_tokenizer={hand} reads the human's hand joints with {hand}'s ee_joints "
                f"tokenizer, but the policy's embodiments {list(owners)} lack {hand}: add {hand} episodes to the "
                "training data"
            )
        elif HAND_JOINTS_SLOT in owners[HUMAN]:
            raise ValueError(f"the human has an {HAND_JOINTS_SLOT} tokenizer of its own; it cannot also read {hand}'s")
        else:
            owners[HUMAN][HAND_JOINTS_SLOT] = hand
        return owners

    def _state_tokenizer_calls(self) -> dict[str, list[tuple[str, list[int] | None]]]:
        """Embodiment -> the tokenizer calls that tokenize its state: (owner, the owner's slot positions, None for
        all of them), its own first."""
        calls = {}
        for name, owners in self.state_tokenizer_owners.items():
            calls[name] = [(name, None)]
            for owner in dict.fromkeys(o for o in owners.values() if o != name):
                borrowed = [slot for slot, o in owners.items() if o == owner]
                calls[name].append((owner, self.embodiment_modules[owner].slot_tokenizers.index_of(borrowed)))
        return calls

    def _check_offsets(self, dataset_meta: Any) -> None:
        lengths = dataset_meta.episodes["length"] if dataset_meta.episodes is not None else []
        longest = max(lengths, default=0)
        if max(self.config.dream_offsets) >= longest:
            raise ValueError(
                f"dream_offsets {self.config.dream_offsets} reach {max(self.config.dream_offsets)} frames ahead but "
                f"the longest episode of {dataset_meta.repo_id} has {longest} frames, so no sample has that future: "
                f"pass smaller --policy.dream_offsets (each < {longest})"
            )

    def set_embodiment_stats(self, dataset_stats: dict) -> None:
        """Use a dataset's per-embodiment statistics for every embodiment it has (the rest keep theirs)."""
        names = embodiments_in_stats(dataset_stats)
        if not names:
            raise ValueError(
                f"the dataset statistics have no per-embodiment entries ({layout.STATE_KEY}@<embodiment>), which "
                f"{self.name} normalises with; restore them with `egox-validate --root DIR --repair` (LeRobot's "
                "merge keeps them; its delete_episodes and split drop them)"
            )
        for name in names:
            self.embodiment_modules[name].normalizer.set_stats(dataset_stats, name)
            if self.chunk_frames is not None:
                self._set_chunk_relative_stats(name)
        self._share_hand_stats()
        self.mixture_weights = mixture_weights(
            {name: frame_count(dataset_stats, name) for name in names}, self.config.mixture_balance
        )

    def _share_hand_stats(self) -> None:
        """Normalise the human's retargeted ``ee_joints`` with the statistics of the robot whose tokenizer reads them
        (the training data holds that robot, :func:`check_human_hand`)."""
        owner = self.state_tokenizer_owners.get(HUMAN, {}).get(HAND_JOINTS_SLOT, HUMAN)
        if owner == HUMAN or not bool(self.embodiment_modules[owner].normalizer.has_stats):
            return
        robot, human = self.embodiment_modules[owner].normalizer, self.embodiment_modules[HUMAN].normalizer
        span = layout.STATE.offsets[HAND_JOINTS_SLOT]
        human.state_mean[span] = robot.state_mean[span]
        human.state_std[span] = robot.state_std[span]

    def _set_chunk_relative_stats(self, name: str) -> None:
        """Normalise the EE-pose actions of ``name`` with the statistics of its chunk-relative targets."""
        if self.chunk_relative_stats is None or name not in self.chunk_relative_stats:
            raise ValueError(
                f"--policy.action_frame=chunk_relative normalises EE-pose actions with statistics of the training "
                f"dataset's chunks, computed from its files, and has none for embodiment {name!r}: build the policy "
                "with the dataset's metadata (make_policy(config, ds_meta=...), as lerobot-train does)"
            )
        norm = self.embodiment_modules[name].normalizer
        for slot, (mean, std) in self.chunk_relative_stats[name].items():
            span = layout.ACTION.offsets[slot]
            norm.action_mean[span] = torch.as_tensor(mean, dtype=norm.action_mean.dtype)
            norm.action_std[span] = torch.as_tensor(std, dtype=norm.action_std.dtype)

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: Any, *, dataset_stats: dict | None = None, **kwargs: Any):
        """Load a checkpoint; with ``dataset_stats`` (finetuning) the dataset's per-embodiment statistics replace
        the checkpoint's for the embodiments that dataset has (derived from its files where ``meta/stats.json`` lost
        them, as when the policy is built)."""
        policy = super().from_pretrained(pretrained_name_or_path, dataset_stats=dataset_stats, **kwargs)
        if dataset_stats is not None:
            policy.set_embodiment_stats(with_embodiment_stats(dataset_stats, kwargs.get("dataset_meta")))
        return policy

    @classmethod
    def _load_as_safetensor(cls, model: Any, model_file: str, map_location: str, strict: bool) -> Any:
        """LeRobot's loading, then every EMA-teacher weight that the checkpoint lacks (a checkpoint trained with
        ``dreaming=false``, or with fewer ``dream_sources``, finetuned with more) starts as a copy of its loaded
        student's, as a new policy's teachers start as copies of their students."""
        model = super()._load_as_safetensor(model, model_file, map_location, strict)
        with safe_open(model_file, framework="pt") as checkpoint:
            saved = set(checkpoint.keys())
        for name, teacher in model.teachers.items():
            student = model.embodiment_modules[name].teacher_modules().state_dict()
            missing = {key: value for key, value in student.items() if f"teachers.{name}.{key}" not in saved}
            if missing:
                teacher.load_state_dict(missing, strict=False)
        return model

    def get_optim_params(self) -> list[dict]:
        """One parameter group of the trainable parameters (the EMA teachers are not), asking for torch's fused
        optimizer kernels where the parameters' device has them: on CPU the fused AdamW step is about 5x faster than
        the per-tensor default, about a tenth of the whole training step (benchmarks/bench_policies.py)."""
        params = [p for p in self.parameters() if p.requires_grad]
        group: dict[str, Any] = {"params": params}
        if params and params[0].device.type in _get_fused_kernels_supported_devices():
            group["fused"] = True
        return [group]

    def train(self, mode: bool = True) -> MXTPlusPolicy:
        super().train(mode)
        self.teachers.eval()
        return self

    def _to_eval(self) -> None:
        """Eval mode for inference; a no-op when already there (``eval()`` walks every submodule: about 1 ms, a tenth
        of a chunk's inference at batch 1 on a 2-core CPU)."""
        if self.training:
            self.eval()

    def reset(self) -> None:
        if self.config.temporal_ensemble_coeff is not None:
            self.temporal_ensembler = ACTTemporalEnsembler(self.config.temporal_ensemble_coeff, self.config.chunk_size)
        else:
            self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)

    @torch.no_grad()
    def update(self) -> None:
        """EMA step of the dream teachers toward the students (called after each optimizer step)."""
        alpha = self.config.ema_decay
        for name, teacher in self.teachers.items():
            student = self.embodiment_modules[name].teacher_modules()
            t_params, s_params = list(teacher.parameters()), list(student.parameters())
            torch._foreach_mul_(t_params, alpha)
            torch._foreach_add_(t_params, s_params, alpha=1.0 - alpha)

    # ----- batch parsing ------------------------------------------------------------------------------------------

    def _groups(self, batch: dict[str, Tensor]) -> list[tuple[str, Tensor | None]]:
        """(embodiment, row indices or None for all rows) per embodiment in the batch, with a clear error for an
        embodiment this policy has no modules for."""
        ids = batch[layout.EMBODIMENT_ID_KEY]
        ids = ids.reshape(ids.shape[0], -1)[:, 0].round().long()
        unique = ids.unique().tolist()
        groups = []
        for emb_id in unique:
            spec = embodiment_by_id(emb_id)
            if spec.name not in self.embodiment_modules:
                raise ValueError(
                    f"embodiment {spec.name!r} (id {emb_id}) is unknown to this {self.name} policy, which has "
                    f"tokenizers and experts for {list(self.embodiment_modules)}. Finetune it on a {spec.name} EgoX "
                    "dataset first: lerobot-train --policy.path=<this pretrained_model> --dataset.root=<that dataset>"
                )
            rows = None if len(unique) == 1 else (ids == emb_id).nonzero().squeeze(1)
            groups.append((spec.name, rows))
        return groups

    @staticmethod
    def _take(value: Tensor, rows: Tensor | None) -> Tensor:
        return value if rows is None else value.index_select(0, rows)

    # ----- model --------------------------------------------------------------------------------------------------

    def _tokenize(self, name: str, images: Tensor, state: Tensor, mask: Tensor) -> TokenGroup:
        """The tokens (n, T, d) of one embodiment's rows (normalised, masked state) with their presence."""
        mods = self.embodiment_modules[name]
        n, k, d = images.shape[0], self.n_tokens_per_slot, self.config.dim_model
        image_map = mods.image_encoder(images)
        groups = [TokenGroup.of(mods.image_aggregator(mods.image_encoder.tokens(image_map)))]
        sources: dict[str, tuple[Tensor, Tensor | None]] = {DREAM_IMAGE_SOURCE: (image_map, None)}
        # Every state slot's tokens at its place in the layout; slots nobody tokenizes stay absent.
        n_slots = len(layout.STATE.slots)
        state_tokens = images.new_zeros(n, n_slots, k, d)
        state_present = torch.zeros(n, n_slots, dtype=torch.bool, device=images.device)
        for owner, index in self.state_tokenizer_calls[name]:
            tokenizers = self.embodiment_modules[owner].slot_tokenizers
            features, valid, tokens, any_valid = tokenizers(state, mask, index)
            if owner == name:
                sources |= _slot_sources(tokenizers, mods.dream_state_slots(), features, valid, index)
            positions = tokenizers.positions(index)
            state_tokens = state_tokens.index_copy(1, positions, tokens)
            state_present = state_present.index_copy(1, positions, any_valid)
        groups.append(TokenGroup.of_slots(state_tokens, state_present))
        if self.config.embodiment_token:
            if mods.embodiment_tokenizer is None:
                groups.append(TokenGroup.absent(n, 1, d, like=images))
            else:
                latent = mods.embodiment_tokenizer(sources)
                groups.append(TokenGroup.of(mods.embodiment_token_norm(latent).unsqueeze(1)))
        return TokenGroup.concatenate(groups)

    def _trunk(self, group: TokenGroup) -> Tensor:
        tokens, present = group.tokens, group.present
        if self.placeholders is not None:
            tokens = torch.where(present.unsqueeze(-1), tokens, self.placeholders.to(tokens.dtype))
            padding = torch.zeros_like(present)
        else:
            tokens = tokens * present.unsqueeze(-1)
            padding = ~present
        return self.trunk(tokens, padding)

    def _normalised_inputs(self, name: str, batch: dict[str, Tensor], rows: Tensor | None) -> tuple[Tensor, ...]:
        """Current-frame image (randomly shifted in training, see ``image_augmentation``), normalised masked state and
        state mask for one embodiment's rows."""
        norm = self.embodiment_modules[name].normalizer
        if not bool(norm.has_stats):
            raise ValueError(f"{self.name} has no statistics for embodiment {name!r}: build it from its dataset")
        images = self._take(_current(batch[layout.IMAGE_KEY], 3), rows)
        images = _float_images(images)
        if self.training and self.config.image_augmentation == "random_shift":
            images = random_shift(images, self.config.random_shift_pixels)
        mask = self._take(_current(batch[layout.STATE_MASK_KEY], 1), rows)
        state = self._take(_current(batch[layout.STATE_KEY], 1), rows)
        state = norm.normalize_state(state, mask)
        return images, state, mask

    def _encode_batch(
        self, batch: dict[str, Tensor], groups: list[tuple[str, Tensor | None]] | None = None
    ) -> tuple[Tensor, list[tuple[str, Tensor | None]]]:
        """Trunk output (B, n_output_tokens, d) for a possibly mixed batch, and the embodiment groups (parsed from the
        batch unless given)."""
        groups = self._groups(batch) if groups is None else groups
        parts = [(rows, self._tokenize(name, *self._normalised_inputs(name, batch, rows))) for name, rows in groups]
        return self._trunk(TokenGroup.merge_rows(parts, batch[layout.STATE_KEY].shape[0])), groups

    def _predict(self, name: str, hidden: Tensor) -> Tensor:
        """Normalised action chunk (n, chunk, 57) from one embodiment's trunk output; dims it lacks are 0."""
        mods = self.embodiment_modules[name]
        flat = hidden.flatten(1)
        chunk = hidden.new_zeros(hidden.shape[0], self.config.chunk_size, layout.ACTION.size)
        for slot, size in mods.action_slots.items():
            start = layout.ACTION.offsets[slot].start
            pred = mods.action_experts[slot](flat).view(-1, self.config.chunk_size, size)
            chunk = chunk.index_copy(2, torch.arange(start, start + size, device=chunk.device), pred)
        return chunk

    # ----- inference ----------------------------------------------------------------------------------------------

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """Unnormalised action chunks (B, chunk, 57); runs tokenizers, trunk and action experts only."""
        self._to_eval()
        hidden, groups = self._encode_batch(batch)
        out = hidden.new_zeros(hidden.shape[0], self.config.chunk_size, layout.ACTION.size)
        for name, rows in groups:
            norm = self.embodiment_modules[name].normalizer
            structural = torch.as_tensor(self.specs[name].action_mask, device=hidden.device)
            chunk = self._predict(name, self._take(hidden, rows)) * norm.action_std + norm.action_mean
            if self.chunk_frames is not None:
                state, mask = (
                    self._take(_current(batch[k], 1), rows) for k in (layout.STATE_KEY, layout.STATE_MASK_KEY)
                )
                chunk = self.chunk_frames[name].to_absolute(state, mask, chunk)
            chunk = chunk * structural
            out = chunk if rows is None else out.index_copy(0, rows, chunk)
        return out

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """One action per env (B, 57) from an action queue (or temporal ensembling)."""
        self._to_eval()
        if self.config.temporal_ensemble_coeff is not None:
            return self.temporal_ensembler.update(self.predict_action_chunk(batch))
        if not self._action_queue:
            actions = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(actions.transpose(0, 1))
        return self._action_queue.popleft()

    # ----- training -----------------------------------------------------------------------------------------------

    def _loss_weight(self, name: str, slot: str) -> float:
        weights = self.config.action_loss_weights
        return float(weights.get(f"{name}.{slot}", weights.get(slot, 1.0)))

    def _action_losses(
        self, name: str, hidden: Tensor, batch: dict[str, Tensor], rows: Tensor | None, valid: Tensor
    ) -> dict:
        """Per action slot: per-sample masked error (:meth:`_action_errors`) on normalised actions and which samples
        have any valid target (``valid`` from :meth:`_target_valid`). Each chunk step's error is the mean over its
        valid dims; the sample's is the sum over the chunk's steps divided by the horizon ``chunk_size`` (Eq. 17's
        ``1/h``), so a step without a valid target (padding past the episode end, a hand out of view) counts 0 and a
        sample near an episode's end weighs as many steps as it has. With ``action_frame=chunk_relative`` the EE-pose
        targets are relative to the chunk's first frame (``lerobot_egox.policies.action_frames``) and valid only where
        the current frame has the reference pose."""
        norm = self.embodiment_modules[name].normalizer
        action, valid = self._take(batch[layout.ACTION_KEY], rows), self._take(valid, rows)
        if self.chunk_frames is not None:
            state, mask = (self._take(_current(batch[k], 1), rows) for k in (layout.STATE_KEY, layout.STATE_MASK_KEY))
            action, valid = self.chunk_frames[name].to_relative(state, mask, action, valid)
        weight = valid.to(hidden.dtype)
        target = (action - norm.action_mean) / norm.action_std * weight
        err = self._action_errors(name, hidden, target) * weight
        out = {}
        for slot in self.embodiment_modules[name].action_slots:
            sl = layout.ACTION.offsets[slot]
            step_dims = weight[..., sl].sum(2)
            step_error = err[..., sl].sum(2) / step_dims.clamp_min(1.0)
            out[slot] = (step_error.sum(1) / self.config.chunk_size, step_dims.sum(1) > 0)
        return out

    def _action_errors(self, name: str, hidden: Tensor, target: Tensor) -> Tensor:
        """Per-element training error (n, chunk, 57) of the action head against normalised targets (0 where
        masked): the L1 of the prediction, or the flow head's squared velocity error."""
        if self.config.action_head == "l1":
            return (self._predict(name, hidden) - target).abs()
        mods = self.embodiment_modules[name]
        err = torch.zeros_like(target)
        for slot, size in mods.action_slots.items():
            dims = slice(layout.ACTION.offsets[slot].start, layout.ACTION.offsets[slot].start + size)
            flat = target[..., dims].flatten(1)
            err[..., dims] = (
                mods.action_experts[slot].velocity_error(hidden.flatten(1), flat).view(target[..., dims].shape)
            )
        return err

    def _target_valid(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, chunk, 57) bool validity of the action targets: the action mask of frame ``index + s`` at chunk step
        ``s`` (gathered from the training dataset's masks), False at padded steps.

        Without the dataset's masks (a policy built without ``dataset_meta``, as in inference) the current frame's
        ``observation.action_mask`` stands for every chunk step, which trains masked future targets toward the
        stored 0 when the mask changes within the chunk; ``lerobot-train`` always builds the policy with them.
        """
        step_ok = ~batch[ACTION_PAD_KEY]
        current = _current(batch[layout.ACTION_MASK_KEY], 1) > 0
        if self.chunk_action_masks is None:
            return step_ok.unsqueeze(-1) & current.unsqueeze(1)
        if INDEX_KEY not in batch:
            raise ValueError(
                f"{self.name} was built with a dataset and masks the action loss per chunk step from its frames' "
                f"action masks, which needs the batch's global frame '{INDEX_KEY}' (LeRobot's training batches have it)"
            )
        valid = self.chunk_action_masks.gather(batch[INDEX_KEY].to(step_ok.device), self.config.chunk_size, ~step_ok)
        if not torch.equal(valid[:, 0], current):
            raise ValueError(
                f"the batch's {layout.ACTION_MASK_KEY} differs from the training dataset's at the batch's "
                f"'{INDEX_KEY}': the batch is not from the dataset this policy was built with"
            )
        return valid

    def _future(self, value: Tensor, rows: Tensor | None, chosen: Tensor | None) -> Tensor:
        """The frames at the dream offsets of (B, 1 + K, ...) inputs for ``rows``: (n, K, ...), or (n, 1, ...) at
        the ``chosen`` offset index of each row."""
        future = self._take(value[:, 1:], rows)
        return future if chosen is None else _pick(future, chosen)

    def _dream_targets(
        self,
        name: str,
        batch: dict[str, Tensor],
        rows: Tensor | None,
        chosen: Tensor | None = None,
        valid: Tensor | None = None,
    ) -> Tensor:
        """Targets at every offset, or at the ``chosen`` one per row: centred EMA-teacher latents (n, K, d) or
        normalised future joint states (n, K, D). Latents are centred by the running centre (0 before the first
        training step), which the teacher's raw latents of the ``valid`` offsets (default: the unpadded ones) then
        move, in training."""
        mods = self.embodiment_modules[name]
        norm = mods.normalizer
        state = self._future(batch[layout.STATE_KEY], rows, chosen)
        mask = self._future(batch[layout.STATE_MASK_KEY], rows, chosen)
        state = norm.normalize_state(state, mask)
        n, k = state.shape[:2]
        if self.config.dream_target == "state":
            parts = [_slot(state, mask, s, mods.state_slots[s])[0] for s in mods.dream_state_slots()]
            return torch.cat(parts, -1)
        teacher = self.teachers[name]
        with torch.no_grad():
            image_map = None
            if DREAM_IMAGE_SOURCE in mods.dream_sources:
                images = self._future(batch[layout.IMAGE_KEY], rows, chosen).flatten(0, 1)
                images = _float_images(images)
                image_map = teacher["image_encoder"](images)
            sources: dict[str, tuple[Tensor, Tensor | None]] = {DREAM_IMAGE_SOURCE: (image_map, None)}
            slots = mods.dream_state_slots()
            if slots:
                index = mods.slot_tokenizers.index_of(slots)
                values, present = mods.slot_tokenizers.gather(state.flatten(0, 1), mask.flatten(0, 1), index)
                features = teacher["slot_encoders"](values, index)
                sources |= _slot_sources(mods.slot_tokenizers, slots, features, present, index)
            latents = teacher["embodiment_tokenizer"](sources).view(n, k, -1)
            center = self.dream_centers[name]
            targets = latents - center.mean
            if self.training:
                if valid is None:
                    valid = ~self._dream_pad(batch, rows)
                    valid = valid if chosen is None else _pick(valid, chosen)
                center.update(latents[valid], self.config.dream_center_momentum)
            return targets

    def _dream_pad(self, batch: dict[str, Tensor], rows: Tensor | None) -> Tensor:
        """(n, K) bool: dream offsets past the episode end."""
        pad = self._take(batch[STATE_PAD_KEY][:, 1:], rows)
        if IMAGE_PAD_KEY in batch:
            pad = pad | self._take(batch[IMAGE_PAD_KEY][:, 1:], rows)
        return pad

    def _chosen_offsets(self, valid: Tensor) -> Tensor | None:
        """With ``dream_offset_sampling=one`` in training: one offset index per row (n,), drawn uniformly among the
        row's valid offsets (any, for a row with none: it stays invalid); else None (every offset)."""
        if not (self.training and self.config.dream_offset_sampling == "one"):
            return None
        weights = valid.float() + (~valid.any(1, keepdim=True)).float()
        return torch.multinomial(weights, 1).squeeze(1)

    def _dream_plan(self, name: str, batch: dict[str, Tensor], rows: Tensor | None) -> DreamPlan:
        """Which offsets of one embodiment's rows the dreaming loss supervises. An offset is valid inside the episode
        and, for ``dream_target=state``, with a valid dreamed dimension."""
        mods = self.embodiment_modules[name]
        valid = ~self._dream_pad(batch, rows)
        dims = None
        if self.config.dream_target == "state":
            mask = self._future(batch[layout.STATE_MASK_KEY], rows, None)
            dims = torch.cat([_slot(mask, mask, s, mods.state_slots[s])[1] for s in mods.dream_state_slots()], -1)
            dims = dims.float()
            valid = valid & (dims.sum(-1) > 0)
        chosen = self._chosen_offsets(valid)
        if chosen is not None:
            valid = _pick(valid, chosen)
            dims = None if dims is None else _pick(dims, chosen)
        return DreamPlan(valid, chosen, dims)

    def _start_dream_targets(
        self, batch: dict[str, Tensor], dreamers: list[tuple[str, Tensor | None]], plans: dict[str, DreamPlan]
    ) -> Future[dict[str, Tensor]]:
        """The dreaming targets of every dreaming embodiment's rows (:meth:`_dream_targets` at their plans). With
        latent targets on a CPU and ``dream_teacher_thread``, the EMA teachers compute them on the teacher thread
        while the caller goes on; else they are computed now."""
        device = batch[layout.STATE_KEY].device

        def targets() -> dict[str, Tensor]:
            return {
                name: self._dream_targets(name, batch, rows, plans[name].chosen, plans[name].valid)
                for name, rows in dreamers
            }

        if dreamers and self.config.dream_teacher_thread and self.teachers and device.type == "cpu":
            return run_in_background(targets, device.type)
        return finished(targets())

    def _dream_loss(self, name: str, hidden: Tensor, plan: DreamPlan, target: Tensor) -> DreamLoss:
        """Per-sample dreaming loss (mean over valid offsets), which samples have a valid offset, and diagnostics, of
        one embodiment's rows at ``plan`` (:meth:`_dream_plan`) against their ``target``."""
        mods = self.embodiment_modules[name]
        valid, chosen, dims = plan
        pred = mods.dream_expert(hidden.flatten(1)).view(target.shape[0], len(self.config.dream_offsets), -1)
        if chosen is not None:
            pred = _pick(pred, chosen)
        if dims is None:
            per_offset = self._latent_loss(pred, target)
            with torch.no_grad():
                constant = self._latent_loss(_constant_latent(target[valid]).expand_as(target), target)
        else:
            per_offset = _masked_smooth_l1(pred, target, dims)
            with torch.no_grad():
                mean = (target * dims)[valid].sum(0) / dims[valid].sum(0).clamp_min(1.0)
                constant = _masked_smooth_l1(mean.expand_as(target), target, dims)
        count = valid.sum(1)
        per_sample = (per_offset * valid).sum(1) / count.clamp_min(1)
        constant_sample = (constant * valid).sum(1) / count.clamp_min(1)
        return DreamLoss(per_sample, count > 0, constant_sample, _mean_pairwise_cosine(target[valid]))

    def _latent_loss(self, pred: Tensor, target: Tensor) -> Tensor:
        """Eq. 6 per offset: 1 - cos + beta * smooth-L1 of the norms."""
        cos = F.cosine_similarity(pred, target, dim=-1)
        magnitude = F.smooth_l1_loss(pred.norm(dim=-1), target.norm(dim=-1), reduction="none")
        return 1.0 - cos + self.config.dream_beta * magnitude

    def _action_loss(self, name: str, hidden: Tensor, batch: dict[str, Tensor], rows: Tensor | None, valid: Tensor):
        """Per-sample action loss: the weighted mean, over the action slots valid in the sample, of each slot's masked
        L1; and which samples have any valid action target."""
        total = weights = None
        for slot, (losses, ok) in self._action_losses(name, hidden, batch, rows, valid).items():
            weight = self._loss_weight(name, slot) * ok.to(losses.dtype)
            total = weight * losses if total is None else total + weight * losses
            weights = weight if weights is None else weights + weight
        return total / weights.clamp_min(1e-12), weights > 0

    def embodiment_weight(self, name: str) -> float:
        """The loss weight of embodiment ``name``'s samples: mixture weight times ``embodiment_loss_weights``."""
        return self.mixture_weights.get(name, 1.0) * self.config.embodiment_loss_weights.get(name, 1.0)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Training loss (Eq. 16 with the weighting of docs/mxt_plus.md): the mixture-weighted mean over samples of
        each sample's action loss (the mean over its valid action slots), plus the mixture-weighted mean over the
        samples with a valid dream offset of ``dream_loss_weight`` times their dreaming loss.
        ``reduction="none"`` returns each sample's action loss plus its weighted dreaming loss, times the sample's
        embodiment weight (mixture weight and ``embodiment_loss_weights``), so that ``lerobot-train
        --sample_weighting`` keeps the embodiment balance on top of its own sample weights.

        Logs ``action_loss`` and ``dream_loss`` (those two means, the latter unweighted by ``dream_loss_weight``),
        and for dreaming ``dream_vs_constant`` (the dreaming loss over that of the best constant prediction of the
        batch's targets: below 1 when the dreams carry information about the sample) and ``dream_target_cos`` (the
        mean pairwise cosine of the batch's targets: near 1 when the targets collapse to one vector). The action loss
        is masked per chunk step with the action masks of the chunk's frames when the policy was built with its
        dataset (``dataset_meta``), else with the current frame's mask (see :meth:`_target_valid`)."""
        if self.config.dreaming and batch[layout.STATE_KEY].ndim != 3:
            raise ValueError(
                f"{self.name} with dreaming needs observations at the dream offsets: train through lerobot-train "
                "(which loads them from observation_delta_indices) or pass (B, 1 + len(dream_offsets), ...) inputs"
            )
        groups = self._groups(batch)
        dreamers = [
            (name, rows)
            for name, rows in groups
            if self.config.dreaming and self.embodiment_modules[name].dream_expert is not None
        ]
        plans = {name: self._dream_plan(name, batch, rows) for name, rows in dreamers}
        dream_targets = self._start_dream_targets(batch, dreamers, plans)
        with awaited_on_error(dream_targets):
            return self._losses(batch, groups, plans, dream_targets, reduction)

    def _losses(
        self,
        batch: dict[str, Tensor],
        groups: list[tuple[str, Tensor | None]],
        plans: dict[str, DreamPlan],
        dream_targets: Future[dict[str, Tensor]],
        reduction: str,
    ) -> tuple[Tensor, dict]:
        """The student's forward and the losses of :meth:`forward`, with the dreaming embodiments' ``plans`` and
        the ``dream_targets`` being computed for them."""
        hidden, _ = self._encode_batch(batch, groups)
        target_valid = self._target_valid(batch)
        zeros = hidden.new_zeros(hidden.shape[0])
        per = {key: zeros for key in ("action", "action_ok", "weight", "dream", "dream_ok", "dream_weight", "const")}
        target_cos = []
        for name, rows in groups:
            group_hidden = self._take(hidden, rows)
            losses, ok = self._action_loss(name, group_hidden, batch, rows, target_valid)
            weight = self.embodiment_weight(name)
            group = {"action": losses, "action_ok": ok.to(losses.dtype), "weight": torch.full_like(losses, weight)}
            if name in plans:
                dreamt = self._dream_loss(name, group_hidden, plans[name], dream_targets.result()[name])
                dream_weight = self.config.dream_loss_weights.get(name, self.config.dream_loss_weight)
                group |= {
                    "dream": dreamt.per_sample,
                    "dream_ok": dreamt.ok.to(losses.dtype),
                    "dream_weight": torch.full_like(losses, dream_weight),
                    "const": dreamt.constant,
                }
                target_cos.append(dreamt.target_cos)
            for key, values in group.items():
                per[key] = _scatter(per[key], rows, values)
        action_loss = _weighted_mean(per["action"], per["action_ok"] * per["weight"])
        dream_weights = per["dream_ok"] * per["weight"]
        loss = action_loss + _weighted_mean(per["dream_weight"] * per["dream"], dream_weights)
        info = {"action_loss": action_loss.item()}
        if self.config.dreaming:
            dream_loss = _weighted_mean(per["dream"], dream_weights)
            info["dream_loss"] = dream_loss.item()
            info["dream_vs_constant"] = (
                dream_loss / _weighted_mean(per["const"], dream_weights).clamp_min(1e-12)
            ).item()
            if target_cos:
                info["dream_target_cos"] = torch.stack(target_cos).nanmean().item()
        if reduction == "none":
            per_sample = per["action"] * per["action_ok"] + per["dream_weight"] * per["dream"] * per["dream_ok"]
            return per["weight"] * per_sample, info
        return loss, info

    # ----- hub card -----------------------------------------------------------------------------------------------

    def generate_model_card(
        self,
        dataset_repo_id: str,
        model_type: str,
        license: str | None,
        tags: list[str] | None,
        cfg: Any = None,
        dataset_meta: Any = None,
    ) -> ModelCard:
        """The EgoX card (``lerobot_egox.policies.model_card``) instead of LeRobot's generic one, checked by the hub
        as LeRobot's is."""
        card = policy_model_card(self, dataset_repo_id, license, tags, cfg=cfg, dataset_meta=dataset_meta)
        card.validate()
        return card

    @torch.no_grad()
    def dream(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor] | None:
        """For a batch of one embodiment's current frames: the dreams (B, K, d) at the offsets ``dream_offsets`` and
        the dreaming target of each current frame itself (B, d), as the dreaming loss compares them; a rollout
        compares the dream of step t at offset k with the target of step t + k. None when the embodiment has no
        dreaming expert (MXT, ``dreaming=false``)."""
        self._to_eval()
        hidden, groups = self._encode_batch(batch)
        if len(groups) != 1:
            raise ValueError(f"dream() takes a batch of one embodiment, got {[name for name, _ in groups]}")
        name = groups[0][0]
        expert = self.embodiment_modules[name].dream_expert
        if expert is None:
            return None
        dreams = expert(hidden.flatten(1)).view(hidden.shape[0], len(self.config.dream_offsets), -1)
        # _dream_targets reads frames 1: of (B, 1 + K, ...) inputs: give it the current frame as frame 1.
        frames = {
            key: _current(batch[key], ndim).unsqueeze(1).expand(-1, 2, *([-1] * ndim))
            for key, ndim in ((layout.IMAGE_KEY, 3), (layout.STATE_KEY, 1), (layout.STATE_MASK_KEY, 1))
        }
        return dreams, self._dream_targets(name, frames, None)[:, 0]


def with_embodiment_stats(dataset_stats: dict | None, dataset_meta: Any | None) -> dict | None:
    """The dataset statistics, with the per-embodiment entries computed from the training dataset's data files on
    disk when ``meta/stats.json`` has none (LeRobot's ``lerobot-edit-dataset`` ``delete_episodes`` and ``split``
    recompute the global statistics and drop them)."""
    if dataset_stats is None or dataset_meta is None or embodiments_in_stats(dataset_stats):
        return dataset_stats
    derived = embodiment_stats(read_data_tables(dataset_meta.root))
    return {**dataset_stats, **derived}


class DreamPlan(NamedTuple):
    """The offsets one embodiment's rows are supervised at: which are valid (n, K) (n, 1 at a ``chosen`` offset
    index per row, with ``dream_offset_sampling=one``; None: every offset), and in state mode which dreamed
    dimensions are (n, K or 1, D)."""

    valid: Tensor
    chosen: Tensor | None
    dims: Tensor | None


class DreamLoss(NamedTuple):
    """Per-sample dreaming losses of one embodiment's rows, which rows have a valid offset, the per-sample loss of
    the best constant prediction, and the mean pairwise cosine of the targets."""

    per_sample: Tensor
    ok: Tensor
    constant: Tensor
    target_cos: Tensor


def _pick(value: Tensor, chosen: Tensor) -> Tensor:
    """Row i's entry at index ``chosen[i]`` of axis 1 of (n, K, ...): (n, 1, ...)."""
    return value[torch.arange(value.shape[0], device=value.device), chosen].unsqueeze(1)


def _scatter(into: Tensor, rows: Tensor | None, values: Tensor) -> Tensor:
    return values if rows is None else into.index_copy(0, rows, values)


def _weighted_mean(values: Tensor, weight: Tensor) -> Tensor:
    return (values * weight).sum() / weight.sum().clamp_min(1e-12)


def _masked_smooth_l1(pred: Tensor, target: Tensor, dims: Tensor) -> Tensor:
    """Smooth-L1 over the valid dimensions ``dims`` (0/1) of the last axis, averaged over them."""
    err = F.smooth_l1_loss(pred, target, reduction="none") * dims
    return err.sum(-1) / dims.sum(-1).clamp_min(1.0)


def _constant_latent(targets: Tensor) -> Tensor:
    """The best constant prediction of latent targets (N, d) under Eq. 6: their mean direction at their mean norm."""
    if targets.shape[0] == 0:
        return targets.new_zeros(targets.shape[-1])
    direction = F.normalize(F.normalize(targets, dim=-1).mean(0), dim=0)
    return direction * targets.norm(dim=-1).mean()


def _mean_pairwise_cosine(targets: Tensor) -> Tensor:
    """Mean cosine between distinct targets (N, d); NaN with fewer than two."""
    n = targets.shape[0]
    if n < 2:
        return targets.new_tensor(float("nan"))
    unit = F.normalize(targets.flatten(1).float(), dim=-1)
    total = unit.sum(0)
    return ((total @ total - n) / (n * (n - 1))).to(targets.dtype)


def mixture_weights(frames: dict[str, int], balance: float) -> dict[str, float]:
    """Per-embodiment sample weights proportional to ``frames_e ** -balance``, averaging 1 over all frames: 0 keeps
    LeRobot's frame-uniform mixture, 1 makes every embodiment weigh alike whatever its number of frames."""
    raw = {name: max(count, 1) ** -balance for name, count in frames.items()}
    mean = sum(raw[name] * count for name, count in frames.items()) / max(sum(frames.values()), 1)
    return {name: weight / mean for name, weight in raw.items()}


class MXTPolicy(MXTPlusPolicy):
    """MXT: MXT+ without embodiment dreaming."""

    config_class = MXTConfig
    name = "mxt"
