"""MXT+ (and MXT) as LeRobot policies.

Per embodiment ``e`` the policy owns (in ``self.embodiment_modules[e]``):

- an image tokenizer: visual backbone (trained from scratch) -> per-location features -> cross-attention
  aggregation to ``n_image_tokens`` tokens;
- one tokenizer per state slot the embodiment has: a per-dimension MLP (each dimension's value becomes a feature
  vector, plus a learned dimension embedding) -> cross-attention aggregation to ``n_state_tokens`` tokens, with
  masked dimensions excluded by a boolean key-padding mask;
- the embodiment tokenizer ``A_e``: one-query cross-attention over the dreaming sources' features (image features,
  ``robot_joints``, ``ee_joints``, each plus a learned source embedding) giving one embodiment latent, which also
  enters the trunk as a token;
- one MLP action expert per action slot, predicting every step of the chunk;
- with dreaming, a dreaming expert predicting one latent per offset in K, and EMA teachers of the dreaming
  sources' encoders and of ``A_e`` (``self.teachers[e]``) that give the stop-gradient targets.

All embodiments share one encoder-decoder trunk with a fixed set of output tokens. A batch that mixes embodiments
is grouped by embodiment for the tokenizers and experts and runs the trunk once. States and actions are
normalised per embodiment over valid dimensions (``lerobot_egox.statistics.valid_stats``); the policy returns
unnormalised actions. The action loss counts, at chunk step ``s``, the dimensions valid in the action mask of frame
``index + s``, read from the training dataset's files (``lerobot_egox.policies.action_masks``).
"""

from __future__ import annotations

import copy
import math
from collections import deque
from typing import Any

import torch
import torch.nn.functional as F
from lerobot.policies.act.modeling_act import ACTTemporalEnsembler
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor, nn

from lerobot_egox import layout
from lerobot_egox.embodiments import EmbodimentSpec, embodiment_by_id, get_embodiment
from lerobot_egox.policies.action_masks import ChunkActionMasks
from lerobot_egox.policies.configuration_mxt_plus import (
    DREAM_IMAGE_SOURCE,
    DREAM_STATE_SOURCES,
    MXTConfig,
    MXTPlusConfig,
)
from lerobot_egox.statistics import embodiments_in_stats, valid_stats

IMAGE_PAD_KEY = f"{layout.IMAGE_KEY}_is_pad"
STATE_PAD_KEY = f"{layout.STATE_KEY}_is_pad"
ACTION_PAD_KEY = f"{layout.ACTION_KEY}_is_pad"
INDEX_KEY = "index"


class SmallCNN(nn.Module):
    """A small from-scratch convolutional backbone: a 4x4 patchify stem then two stride-2 conv blocks (1/16)."""

    def __init__(self, out_channels: int) -> None:
        super().__init__()
        widths = (32, 64, out_channels)
        self.net = nn.Sequential(
            nn.Conv2d(3, widths[0], kernel_size=4, stride=4),
            nn.GroupNorm(8, widths[0]),
            nn.SiLU(),
            nn.Conv2d(widths[0], widths[1], kernel_size=3, stride=2, padding=1),
            nn.GroupNorm(8, widths[1]),
            nn.SiLU(),
            nn.Conv2d(widths[1], widths[2], kernel_size=3, stride=2, padding=1),
            nn.GroupNorm(8, widths[2]),
            nn.SiLU(),
        )
        self.out_channels = out_channels

    def forward(self, images: Tensor) -> Tensor:
        return self.net(images)


def _resnet18() -> nn.Module:
    """A ResNet18 without its pooling and classifier, GroupNorm instead of BatchNorm, random init (1/32)."""
    import torchvision

    net = torchvision.models.resnet18(weights=None, norm_layer=lambda c: nn.GroupNorm(32, c))
    body = nn.Sequential(*list(net.children())[:-2])
    body.out_channels = 512
    return body


def sinusoidal_2d(height: int, width: int, dim: int) -> Tensor:
    """(height * width, dim) fixed 2D sine-cosine position features, row-major."""
    quarter = dim // 4
    freqs = torch.exp(-math.log(10000.0) * torch.arange(quarter) / max(quarter, 1))
    ys, xs = torch.meshgrid(torch.arange(height).float(), torch.arange(width).float(), indexing="ij")
    parts = [f(c.reshape(-1, 1) * freqs) for c in (ys, xs) for f in (torch.sin, torch.cos)]
    out = torch.cat(parts, dim=-1)
    return F.pad(out, (0, dim - out.shape[-1]))


class ImageEncoder(nn.Module):
    """Visual backbone -> per-location features of width ``dim`` plus 2D position features: (B, L, dim)."""

    def __init__(self, backbone: str, dim: int) -> None:
        super().__init__()
        self.backbone = SmallCNN(dim) if backbone == "small_cnn" else _resnet18()
        self.proj = nn.Conv2d(self.backbone.out_channels, dim, kernel_size=1)
        self.dim = dim
        self._pos: dict[tuple[int, int], Tensor] = {}

    def forward(self, images: Tensor) -> Tensor:
        feats = self.proj(self.backbone(images))
        height, width = feats.shape[-2:]
        pos = self._pos.get((height, width))
        if pos is None or pos.device != feats.device:
            pos = sinusoidal_2d(height, width, self.dim).to(feats.device)
            self._pos[(height, width)] = pos
        return feats.flatten(2).transpose(1, 2) + pos.to(feats.dtype)


class StateEncoder(nn.Module):
    """A per-dimension MLP for one state slot: each dimension's value -> a feature vector plus a learned dimension
    embedding, (B, size) -> (B, size, dim). The first layer is per dimension with unit-scale random weights and
    biases, so the features keep the value's magnitude (a LayerNorm here would keep only its sign)."""

    def __init__(self, size: int, dim: int) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.randn(size, dim))
        self.bias = nn.Parameter(torch.randn(size, dim))
        self.out = nn.Linear(dim, dim)
        self.dim_embedding = nn.Parameter(torch.randn(size, dim) * 0.02)

    def forward(self, values: Tensor) -> Tensor:
        return self.out(F.silu(values.unsqueeze(-1) * self.scale + self.bias)) + self.dim_embedding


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


class EmbodimentTokenizer(nn.Module):
    """``A_e``: one-query cross-attention over the dreaming sources' features (each plus its learned source
    embedding ``r_m``) -> one embodiment latent (B, dim)."""

    def __init__(self, sources: list[str], dim: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.sources = list(sources)
        self.source_embedding = nn.Parameter(torch.randn(len(sources), dim) * 0.02)
        self.aggregator = TokenAggregator(dim, 1, n_heads, dropout)

    def forward(self, features: dict[str, tuple[Tensor, Tensor]]) -> Tensor:
        """``features``: source -> ((B, L, dim) features, (B, L) bool valid); image features are always valid."""
        seqs, valid = [], []
        for i, source in enumerate(self.sources):
            feats, ok = features[source]
            seqs.append(feats + self.source_embedding[i])
            valid.append(ok)
        return self.aggregator(torch.cat(seqs, 1), ~torch.cat(valid, 1))[:, 0]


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
        for key, prefix in ((layout.STATE_KEY, "state"), (layout.ACTION_KEY, "action")):
            values = valid_stats(stats, key, embodiment)
            getattr(self, f"{prefix}_mean").copy_(torch.as_tensor(values["mean"]))
            getattr(self, f"{prefix}_std").copy_(torch.as_tensor(values["std"]))
        self.has_stats.fill_(True)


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
        self.state_encoders = nn.ModuleDict({slot: StateEncoder(size, d) for slot, size in self.state_slots.items()})
        self.state_aggregators = nn.ModuleDict(
            {slot: TokenAggregator(d, config.n_state_tokens, heads, drop) for slot in self.state_slots}
        )
        use_latent = config.embodiment_token or (config.dreaming and config.dream_target == "latent")
        self.embodiment_tokenizer = (
            EmbodimentTokenizer(self.dream_sources, d, heads, drop) if use_latent and self.dream_sources else None
        )
        trunk_out = config.n_output_tokens * d
        self.action_experts = nn.ModuleDict(
            {
                slot: _mlp(trunk_out, config.expert_hidden_dim, config.chunk_size * size)
                for slot, size in self.action_slots.items()
            }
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
        """The student modules the EMA teacher copies: the dreaming sources' encoders and ``A_e``."""
        modules: dict[str, nn.Module] = {"embodiment_tokenizer": self.embodiment_tokenizer}
        if DREAM_IMAGE_SOURCE in self.dream_sources:
            modules["image_encoder"] = self.image_encoder
        for slot in self.dream_state_slots():
            modules[slot] = self.state_encoders[slot]
        return nn.ModuleDict(modules)


def _encode_dream_sources(
    encoders: nn.ModuleDict,
    sources: list[str],
    image_feats: Tensor | None,
    state: Tensor,
    mask: Tensor,
    state_slots: dict[str, int],
) -> dict[str, tuple[Tensor, Tensor]]:
    """Features of the dreaming sources for the teacher: image features (given) and the joint slots'
    per-dimension features from ``encoders`` (slot -> encoder)."""
    out: dict[str, tuple[Tensor, Tensor]] = {}
    for source in sources:
        if source == DREAM_IMAGE_SOURCE:
            out[source] = (image_feats, torch.ones(image_feats.shape[:2], dtype=torch.bool, device=state.device))
            continue
        values, valid = _slot(state, mask, source, state_slots[source])
        out[source] = (encoders[source](values), valid)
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
        names = list(config.embodiments)
        names += [e for e in embodiments_in_stats(dataset_stats or {}) if e not in names]
        if not names:
            raise ValueError(
                "MXT+ needs at least one embodiment: build it from an EgoX dataset (its meta/stats.json has "
                "per-embodiment statistics) or set --policy.embodiments"
            )
        config.embodiments = names
        if config.dreaming and dataset_meta is not None:
            self._check_offsets(dataset_meta)
        # The training dataset's per-frame action masks (not saved): masks the loss at every chunk step.
        self.chunk_action_masks = ChunkActionMasks.from_dataset(dataset_meta.root) if dataset_meta is not None else None
        self.specs = {name: get_embodiment(name) for name in names}
        self.embodiment_modules = nn.ModuleDict({name: EmbodimentModules(self.specs[name], config) for name in names})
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
        if dataset_stats is not None:
            self.set_embodiment_stats(dataset_stats)
        self.reset()

    # ----- set-up -------------------------------------------------------------------------------------------------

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
                f"{self.name} normalises with; write the dataset with EgoXDatasetWriter or egox-convert (LeRobot's "
                "merge keeps them; recomputing stats with other tools drops them)"
            )
        for name in names:
            self.embodiment_modules[name].normalizer.set_stats(dataset_stats, name)

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: Any, *, dataset_stats: dict | None = None, **kwargs: Any):
        """Load a checkpoint; with ``dataset_stats`` (finetuning) the dataset's per-embodiment statistics replace
        the checkpoint's for the embodiments that dataset has."""
        policy = super().from_pretrained(pretrained_name_or_path, dataset_stats=dataset_stats, **kwargs)
        if dataset_stats is not None:
            policy.set_embodiment_stats(dataset_stats)
        return policy

    def get_optim_params(self) -> list[dict]:
        return [{"params": [p for p in self.parameters() if p.requires_grad]}]

    def train(self, mode: bool = True) -> MXTPlusPolicy:
        super().train(mode)
        self.teachers.eval()
        return self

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

    def _tokenize(self, name: str, images: Tensor, state: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """Tokens (n, T, d) and their presence (n, T) bool for one embodiment's rows (normalised, masked state)."""
        mods = self.embodiment_modules[name]
        n, k = images.shape[0], self.n_tokens_per_slot
        image_feats = mods.image_encoder(images)
        tokens = [mods.image_aggregator(image_feats)]
        present = [torch.ones(n, tokens[0].shape[1], dtype=torch.bool, device=images.device)]
        sources = {DREAM_IMAGE_SOURCE: (image_feats, present[0].new_ones(image_feats.shape[:2]))}
        for slot in layout.STATE.slots:
            if slot.name not in mods.state_slots:
                tokens.append(images.new_zeros(n, k, self.config.dim_model))
                present.append(torch.zeros(n, k, dtype=torch.bool, device=images.device))
                continue
            values, valid = _slot(state, mask, slot.name, mods.state_slots[slot.name])
            any_valid = valid.any(-1)
            # A row with no valid dimension attends to its zeros (finite); its tokens are then dropped.
            padding = ~valid & any_valid.unsqueeze(-1)
            feats = mods.state_encoders[slot.name](values)
            sources[slot.name] = (feats, valid)
            tokens.append(mods.state_aggregators[slot.name](feats, padding))
            present.append(any_valid.unsqueeze(-1).expand(n, k))
        if self.config.embodiment_token:
            if mods.embodiment_tokenizer is None:
                tokens.append(images.new_zeros(n, 1, self.config.dim_model))
                present.append(torch.zeros(n, 1, dtype=torch.bool, device=images.device))
            else:
                tokens.append(mods.embodiment_tokenizer(sources).unsqueeze(1))
                present.append(torch.ones(n, 1, dtype=torch.bool, device=images.device))
        return torch.cat(tokens, 1), torch.cat(present, 1)

    def _trunk(self, tokens: Tensor, present: Tensor) -> Tensor:
        if self.placeholders is not None:
            tokens = torch.where(present.unsqueeze(-1), tokens, self.placeholders.to(tokens.dtype))
            padding = torch.zeros_like(present)
        else:
            tokens = tokens * present.unsqueeze(-1)
            padding = ~present
        return self.trunk(tokens, padding)

    def _normalised_inputs(self, name: str, batch: dict[str, Tensor], rows: Tensor | None) -> tuple[Tensor, ...]:
        """Current-frame image, normalised masked state and state mask for one embodiment's rows."""
        norm = self.embodiment_modules[name].normalizer
        if not bool(norm.has_stats):
            raise ValueError(f"{self.name} has no statistics for embodiment {name!r}: build it from its dataset")
        images = self._take(_current(batch[layout.IMAGE_KEY], 3), rows)
        images = images.float() / 255.0 if images.dtype == torch.uint8 else images
        mask = self._take(_current(batch[layout.STATE_MASK_KEY], 1), rows)
        state = self._take(_current(batch[layout.STATE_KEY], 1), rows)
        state = (state - norm.state_mean) / norm.state_std * mask
        return images, state, mask

    def _encode_batch(self, batch: dict[str, Tensor]) -> tuple[Tensor, list[tuple[str, Tensor | None]]]:
        """Trunk output (B, n_output_tokens, d) for a possibly mixed batch, and the embodiment groups."""
        groups = self._groups(batch)
        outputs = []
        for name, rows in groups:
            tokens, present = self._tokenize(name, *self._normalised_inputs(name, batch, rows))
            outputs.append((rows, tokens, present))
        if len(outputs) == 1:
            tokens, present = outputs[0][1], outputs[0][2]
        else:
            batch_size = batch[layout.STATE_KEY].shape[0]
            tokens = outputs[0][1].new_zeros(batch_size, *outputs[0][1].shape[1:])
            present = outputs[0][2].new_zeros(batch_size, outputs[0][2].shape[1])
            for rows, tok, pres in outputs:
                tokens = tokens.index_copy(0, rows, tok)
                present = present.index_copy(0, rows, pres)
        return self._trunk(tokens, present), groups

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
        self.eval()
        hidden, groups = self._encode_batch(batch)
        out = hidden.new_zeros(hidden.shape[0], self.config.chunk_size, layout.ACTION.size)
        for name, rows in groups:
            norm = self.embodiment_modules[name].normalizer
            structural = torch.as_tensor(self.specs[name].action_mask, device=hidden.device)
            chunk = self._predict(name, self._take(hidden, rows))
            chunk = (chunk * norm.action_std + norm.action_mean) * structural
            out = chunk if rows is None else out.index_copy(0, rows, chunk)
        return out

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """One action per env (B, 57) from an action queue (or temporal ensembling)."""
        self.eval()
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
        """Per action slot: per-sample masked L1 on normalised actions (mean over the valid dims of the unpadded
        steps, ``valid`` from :meth:`_target_valid`) and which samples have any valid target."""
        norm = self.embodiment_modules[name].normalizer
        pred = self._predict(name, hidden)
        target = (self._take(batch[layout.ACTION_KEY], rows) - norm.action_mean) / norm.action_std
        weight = self._take(valid, rows).to(pred.dtype)
        err = (pred - target).abs() * weight
        out = {}
        for slot in self.embodiment_modules[name].action_slots:
            sl = layout.ACTION.offsets[slot]
            total = weight[..., sl].sum((1, 2))
            out[slot] = (err[..., sl].sum((1, 2)) / total.clamp_min(1.0), total > 0)
        return out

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

    def _dream_targets(self, name: str, batch: dict[str, Tensor], rows: Tensor | None) -> Tensor:
        """Targets at every offset: EMA-teacher latents (n, K, d) or normalised future joint states (n, K, D)."""
        mods = self.embodiment_modules[name]
        norm = mods.normalizer
        state = self._take(batch[layout.STATE_KEY][:, 1:], rows)
        mask = self._take(batch[layout.STATE_MASK_KEY][:, 1:], rows)
        state = (state - norm.state_mean) / norm.state_std * mask
        n, k = state.shape[:2]
        if self.config.dream_target == "state":
            parts = [_slot(state, mask, s, mods.state_slots[s])[0] for s in mods.dream_state_slots()]
            return torch.cat(parts, -1)
        teacher = self.teachers[name]
        with torch.no_grad():
            image_feats = None
            if DREAM_IMAGE_SOURCE in mods.dream_sources:
                images = self._take(batch[layout.IMAGE_KEY][:, 1:], rows).flatten(0, 1)
                images = images.float() / 255.0 if images.dtype == torch.uint8 else images
                image_feats = teacher["image_encoder"](images)
            flat_state, flat_mask = state.flatten(0, 1), mask.flatten(0, 1)
            sources = _encode_dream_sources(
                teacher, mods.dream_sources, image_feats, flat_state, flat_mask, mods.state_slots
            )
            return teacher["embodiment_tokenizer"](sources).view(n, k, -1)

    def _dream_loss(self, name: str, hidden: Tensor, batch: dict[str, Tensor], rows: Tensor | None) -> tuple:
        """Per-sample dreaming loss (mean over valid offsets) and which samples have a valid offset."""
        mods = self.embodiment_modules[name]
        target = self._dream_targets(name, batch, rows)
        n, k = target.shape[:2]
        pred = mods.dream_expert(hidden.flatten(1)).view(n, k, -1)
        pad = self._take(batch[STATE_PAD_KEY][:, 1:], rows)
        if IMAGE_PAD_KEY in batch:
            pad = pad | self._take(batch[IMAGE_PAD_KEY][:, 1:], rows)
        valid = ~pad
        if self.config.dream_target == "latent":
            cos = F.cosine_similarity(pred, target, dim=-1)
            magnitude = F.smooth_l1_loss(pred.norm(dim=-1), target.norm(dim=-1), reduction="none")
            per_offset = 1.0 - cos + self.config.dream_beta * magnitude
        else:
            mask = self._take(batch[layout.STATE_MASK_KEY][:, 1:], rows)
            dims = torch.cat([_slot(mask, mask, s, mods.state_slots[s])[1] for s in mods.dream_state_slots()], -1).to(
                pred.dtype
            )
            err = F.smooth_l1_loss(pred, target, reduction="none") * dims
            per_offset = err.sum(-1) / dims.sum(-1).clamp_min(1.0)
            valid = valid & (dims.sum(-1) > 0)
        count = valid.sum(1)
        per_sample = (per_offset * valid).sum(1) / count.clamp_min(1)
        return per_sample, count > 0

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Training loss: sum over embodiments of weighted per-slot action losses plus weighted dreaming losses
        (Eq. 16); ``reduction="none"`` gives per-sample losses instead. Logs the unweighted sums. The action loss
        is masked per chunk step with the action masks of the chunk's frames when the policy was built with its
        dataset (``dataset_meta``), else with the current frame's mask (see :meth:`_target_valid`)."""
        if self.config.dreaming and batch[layout.STATE_KEY].ndim != 3:
            raise ValueError(
                f"{self.name} with dreaming needs observations at the dream offsets: train through lerobot-train "
                "(which loads them from observation_delta_indices) or pass (B, 1 + len(dream_offsets), ...) inputs"
            )
        hidden, groups = self._encode_batch(batch)
        target_valid = self._target_valid(batch)
        batch_size = hidden.shape[0]
        per_sample = hidden.new_zeros(batch_size)
        action_total = hidden.new_zeros(())
        dream_total = hidden.new_zeros(())
        weighted_dream = hidden.new_zeros(())
        for name, rows in groups:
            group_hidden = self._take(hidden, rows)
            group_sample = group_hidden.new_zeros(group_hidden.shape[0])
            for slot, (losses, ok) in self._action_losses(name, group_hidden, batch, rows, target_valid).items():
                weight = self._loss_weight(name, slot)
                action_total = action_total + weight * _masked_mean(losses, ok)
                group_sample = group_sample + weight * losses * ok
            if self.config.dreaming and self.embodiment_modules[name].dream_expert is not None:
                losses, ok = self._dream_loss(name, group_hidden, batch, rows)
                weight = self.config.dream_loss_weights.get(name, self.config.dream_loss_weight)
                dream = _masked_mean(losses, ok)
                dream_total = dream_total + dream
                weighted_dream = weighted_dream + weight * dream
                group_sample = group_sample + weight * losses * ok
            per_sample = group_sample if rows is None else per_sample.index_copy(0, rows, group_sample)
        loss = action_total + weighted_dream
        info = {"action_loss": action_total.item()}
        if self.config.dreaming:
            info["dream_loss"] = dream_total.item()
        if reduction == "none":
            return per_sample, info
        return loss, info


def _masked_mean(values: Tensor, ok: Tensor) -> Tensor:
    return (values * ok).sum() / ok.sum().clamp_min(1)


class MXTPolicy(MXTPlusPolicy):
    """MXT: MXT+ without embodiment dreaming."""

    config_class = MXTConfig
    name = "mxt"
