"""The GTA-VLA flow-matching action head (`transformer.*` in a checkpoint).

Module names, shapes and the order of operations follow `models/transformer.py`
(`SoftPromptedTransformer`) of the reference, so official weights load strictly. The
released head is a ViT-style self-attention stack over one concatenated sequence:

    [action tokens | vlm_proj(VLM features) | main_visual_proj(main view)? | aux_visual_proj(wrist)]
    + pos_emb, then soft prompts (if any) appended after the positional embedding.

Action tokens are `action_encoder(concat(noisy action, proprio, time embedding))`; the
decoder reads the action positions only. The head predicts the clean action.

For sampling, `encode_context` projects everything that is constant across the
denoising steps once, and `denoise` runs one step on static shapes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from gta_app.policy.action_space import action_dim

TIME_MAX_PERIOD = 100


@dataclass(frozen=True)
class HeadConfig:
    """Hyper-parameters of the head, as a checkpoint's config.json states them."""

    hidden_size: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    dim_time: int = 32
    max_len_seq: int = 512
    num_actions: int = 30
    num_views: int = 3
    use_proprio: bool = True  # recorded only: the reference head always concatenates proprio
    use_multilayer_proj: bool = False
    proj_num_layers: int = 2
    proj_hidden_size: int | None = None
    proj_dropout: float = 0.1
    use_soft_prompt: bool = True
    use_hetero_proj: bool = False
    num_domains: int = 30
    len_soft_prompts: int = 32
    use_dual_frequency: bool = False
    dim_action: int = 20
    dim_proprio: int = 20
    feature_dim: int = 2048
    """Width of the VLM hidden states and of the merged vision-tower tokens."""

    @classmethod
    def from_config(
        cls, config: Mapping[str, Any], *, vlm_dim: int, vision_dim: int | None = None
    ) -> HeadConfig:
        """Read the head's keys from config.json; missing keys take the reference defaults.

        `vlm_dim` is the backbone's text hidden size and `vision_dim` its vision
        tower's output size; the reference projects both with one input width.
        """
        vision_dim = vlm_dim if vision_dim is None else vision_dim
        if vision_dim != vlm_dim:
            raise ValueError(
                f"the reference head projects VLM and vision features with one input width; "
                f"got text hidden {vlm_dim} and vision output {vision_dim}"
            )
        defaults = cls()
        values: dict[str, Any] = {}
        for name in (
            "hidden_size", "depth", "num_heads", "dim_time", "max_len_seq", "num_actions",
            "num_views", "proj_num_layers", "num_domains", "len_soft_prompts",
        ):
            values[name] = _int_key(config, name, getattr(defaults, name))
        for name in ("mlp_ratio", "proj_dropout"):
            values[name] = _float_key(config, name, getattr(defaults, name))
        for name in (
            "use_proprio", "use_multilayer_proj", "use_soft_prompt", "use_hetero_proj",
            "use_dual_frequency",
        ):
            values[name] = _bool_key(config, name, getattr(defaults, name))
        hidden = config.get("proj_hidden_size")
        values["proj_hidden_size"] = None if hidden is None else _int_key(config, "proj_hidden_size", 0)
        mode = config.get("action_mode", "ee6d")
        if not isinstance(mode, str):
            raise ValueError(f"action_mode must be a string, got {mode!r}")
        values["dim_action"] = values["dim_proprio"] = action_dim(mode)
        values["feature_dim"] = vlm_dim
        head = cls(**values)
        head.validate()
        return head

    def validate(self) -> None:
        """Reject combinations the reference cannot build, naming the keys."""
        positive = ("hidden_size", "depth", "num_heads", "dim_time", "max_len_seq", "num_actions",
                    "num_views", "num_domains", "dim_action", "dim_proprio", "feature_dim")
        bad = [f"{n}={getattr(self, n)}" for n in positive if getattr(self, n) <= 0]
        if bad:
            raise ValueError(f"head config values must be positive: {', '.join(bad)}")
        if self.hidden_size % self.num_heads:
            raise ValueError(f"hidden_size {self.hidden_size} is not divisible by num_heads {self.num_heads}")
        if self.mlp_ratio <= 0:
            raise ValueError(f"mlp_ratio must be positive, got {self.mlp_ratio}")
        if self.use_multilayer_proj and self.proj_num_layers not in (2, 3):
            raise ValueError(f"proj_num_layers must be 2 or 3, got {self.proj_num_layers}")
        if self.proj_hidden_size is not None and self.proj_hidden_size <= 0:
            raise ValueError(f"proj_hidden_size must be positive or null, got {self.proj_hidden_size}")
        if not 0.0 <= self.proj_dropout < 1.0:
            raise ValueError(f"proj_dropout must be in [0, 1), got {self.proj_dropout}")
        if self.use_soft_prompt and self.len_soft_prompts < 0:
            raise ValueError(f"len_soft_prompts must be >= 0, got {self.len_soft_prompts}")
        if self.num_actions >= self.max_len_seq:
            raise ValueError(
                f"num_actions {self.num_actions} leaves no room in max_len_seq {self.max_len_seq}"
            )

    @property
    def aux_views(self) -> int:
        """Views after the primary one; their vision tokens are the head's aux (wrist) tokens."""
        return self.num_views - 1

    @property
    def num_soft_prompts(self) -> int:
        return self.len_soft_prompts if self.use_soft_prompt else 0

    @property
    def needs_domain_id(self) -> bool:
        return self.use_soft_prompt or self.use_hetero_proj


def _int_key(config: Mapping[str, Any], name: str, default: int) -> int:
    value = config.get(name, default)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"config key {name!r} must be an integer, got {value!r}")
    return value


def _float_key(config: Mapping[str, Any], name: str, default: float) -> float:
    value = config.get(name, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"config key {name!r} must be a finite number, got {value!r}")
    return float(value)


def _bool_key(config: Mapping[str, Any], name: str, default: bool) -> bool:
    value = config.get(name, default)
    if not isinstance(value, bool):
        raise ValueError(f"config key {name!r} must be true or false, got {value!r}")
    return value


def timestep_embedding(t: torch.Tensor, dim: int, max_period: int = TIME_MAX_PERIOD) -> torch.Tensor:
    """Sinusoidal embedding [B, dim] of t [B], cos then sin, computed in t's dtype."""
    half = dim // 2
    freqs = torch.exp(
        -math.log(max_period) * torch.arange(half, dtype=t.dtype, device=t.device) / half
    )
    args = t[:, None] * freqs[None]
    embedding = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        embedding = torch.cat([embedding, torch.zeros_like(embedding[:, :1])], dim=-1)
    return embedding


class DomainAwareLinear(nn.Module):
    """A linear layer with one weight and bias per robot domain (`fc`, `bias` embeddings)."""

    def __init__(self, in_features: int, out_features: int, num_domains: int) -> None:
        super().__init__()
        self.in_features = in_features
        self.out_features = out_features
        self.fc = nn.Embedding(num_domains, out_features * in_features)
        self.bias = nn.Embedding(num_domains, out_features)

    def forward(self, x: torch.Tensor, domain_id: torch.Tensor) -> torch.Tensor:
        batch = domain_id.shape[0]
        weight = self.fc(domain_id).view(batch, self.in_features, self.out_features).to(x.dtype)
        bias = self.bias(domain_id).view(batch, 1, self.out_features).to(x.dtype)
        return torch.matmul(x, weight) + bias


class MultiLayerProjector(nn.Module):
    """Linear -> GELU(tanh) -> Dropout -> Linear (-> GELU -> Dropout -> Linear), as `proj.N`."""

    def __init__(self, in_features: int, out_features: int, hidden: int | None, num_layers: int,
                 dropout: float) -> None:
        super().__init__()
        hidden = int(math.sqrt(in_features * out_features)) if hidden is None else hidden
        if num_layers == 2:
            widths = [in_features, hidden, out_features]
        else:
            widths = [in_features, int((in_features * 2 + hidden) / 3),
                      int((hidden * 2 + out_features) / 3), out_features]
        layers: list[nn.Module] = []
        for i, (width_in, width_out) in enumerate(zip(widths[:-1], widths[1:])):
            if i:
                layers += [nn.GELU(approximate="tanh"), nn.Dropout(dropout)]
            layers.append(nn.Linear(width_in, width_out))
        self.proj = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x)


class Attention(nn.Module):
    """Multi-head self-attention with a fused qkv projection, via SDPA."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        """`key_mask` [B, 1, 1, L] bool: the keys to attend to (padding is False)."""
        batch, length, dim = x.shape
        qkv = self.qkv(x).view(batch, length, 3, self.num_heads, dim // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=key_mask)
        return self.proj(out.transpose(1, 2).reshape(batch, length, dim))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class TransformerBlock(nn.Module):
    """Pre-LN block: x + attn(norm1(x)), then x + mlp(norm2(x))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), key_mask)
        return x + self.mlp(self.norm2(x))


class SoftPromptedTransformer(nn.Module):
    """The action head; `state_dict()` keys equal the checkpoint's `transformer.*` keys.

    Built in eval mode: it is only used for inference, where dropout is off.
    """

    def __init__(self, config: HeadConfig) -> None:
        super().__init__()
        config.validate()
        self.config = config
        c = config
        self.blocks = nn.ModuleList(
            TransformerBlock(c.hidden_size, c.num_heads, c.mlp_ratio) for _ in range(c.depth)
        )
        self.vlm_proj = self._projector()
        self.aux_visual_proj = self._projector()
        if c.use_dual_frequency:
            self.main_visual_proj = self._projector()
        self.pos_emb = nn.Parameter(torch.zeros(1, c.max_len_seq, c.hidden_size))
        self.norm = nn.LayerNorm(c.hidden_size)
        encoder_in = c.dim_action + c.dim_time + c.dim_proprio
        if c.use_soft_prompt:
            self.action_encoder = DomainAwareLinear(encoder_in, c.hidden_size, c.num_domains)
            self.action_decoder = DomainAwareLinear(c.hidden_size, c.dim_action, c.num_domains)
            if c.len_soft_prompts > 0:
                self.soft_prompt_hub = nn.Embedding(c.num_domains, c.len_soft_prompts * c.hidden_size)
        else:
            self.action_encoder = nn.Linear(encoder_in, c.hidden_size)
            self.action_decoder = nn.Linear(c.hidden_size, c.dim_action)
        self.eval()

    def _projector(self) -> nn.Module:
        c = self.config
        if c.use_hetero_proj:
            return DomainAwareLinear(c.feature_dim, c.hidden_size, c.num_domains)
        if c.use_multilayer_proj:
            return MultiLayerProjector(c.feature_dim, c.hidden_size, c.proj_hidden_size,
                                       c.proj_num_layers, c.proj_dropout)
        return nn.Linear(c.feature_dim, c.hidden_size)

    def _project(self, module: nn.Module, x: torch.Tensor, domain_id: torch.Tensor | None) -> torch.Tensor:
        return module(x, domain_id) if self.config.use_hetero_proj else module(x)

    def _check_domain(self, domain_id: torch.Tensor | None, batch: int) -> None:
        if self.config.needs_domain_id and (domain_id is None or domain_id.shape != (batch,)):
            raise ValueError(f"this head is domain-aware: pass domain_id as a [{batch}] integer tensor")

    def vlm_token_budget(self, aux_tokens: int, main_tokens: int = 0) -> int:
        """How many VLM tokens fit beside the actions and the visual tokens."""
        budget = self.config.max_len_seq - self.config.num_actions - aux_tokens - main_tokens
        if budget < 0:
            raise ValueError(
                f"{self.config.num_actions} actions + {aux_tokens} wrist + {main_tokens} main tokens "
                f"exceed max_len_seq {self.config.max_len_seq}"
            )
        return budget

    def context_mask(self, aux_token_mask: torch.Tensor | None, vlm_tokens: int,
                     main_tokens: int = 0) -> torch.Tensor | None:
        """Context tokens to attend to, [B, T_ctx] bool, from the wrist tokens' mask.

        aux_token_mask [B, T_aux] is False on the tokens of a view that is missing (padded
        with zeros); every VLM, main-view and soft-prompt token is kept. `vlm_tokens` is the
        count after truncation to the budget.
        """
        if aux_token_mask is None:
            return None
        batch = aux_token_mask.shape[0]
        device = aux_token_mask.device
        prefix = torch.ones(batch, vlm_tokens + main_tokens, dtype=torch.bool, device=device)
        suffix = torch.ones(batch, self.config.num_soft_prompts, dtype=torch.bool, device=device)
        return torch.cat([prefix, aux_token_mask.to(torch.bool), suffix], dim=1)

    def encode_context(
        self,
        vlm_features: torch.Tensor,
        aux_visual_inputs: torch.Tensor,
        main_visual_inputs: torch.Tensor | None = None,
        domain_id: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Everything after the action tokens, projected, with positions and soft prompts.

        vlm_features [B, T_vlm, D] (truncated to the budget), aux_visual_inputs
        [B, T_aux, D], main_visual_inputs [B, T_main, D] in dual-frequency mode (the
        reference's CoT path gives such a head none).
        Returns [B, T_ctx, hidden]: constant across denoising steps.
        """
        c = self.config
        batch = vlm_features.shape[0]
        self._check_domain(domain_id, batch)
        for name, x in (("vlm_features", vlm_features), ("aux_visual_inputs", aux_visual_inputs),
                        ("main_visual_inputs", main_visual_inputs)):
            if x is not None and (x.ndim != 3 or x.shape[0] != batch or x.shape[2] != c.feature_dim):
                raise ValueError(f"{name} must be [{batch}, T, {c.feature_dim}], got {tuple(x.shape)}")
        if main_visual_inputs is not None and not c.use_dual_frequency:
            raise ValueError("main_visual_inputs are read only by a use_dual_frequency head")
        main_tokens = 0 if main_visual_inputs is None else main_visual_inputs.shape[1]
        budget = self.vlm_token_budget(aux_visual_inputs.shape[1], main_tokens)
        parts = [self._project(self.vlm_proj, vlm_features[:, :budget], domain_id)]
        if main_visual_inputs is not None:
            parts.append(self._project(self.main_visual_proj, main_visual_inputs, domain_id))
        parts.append(self._project(self.aux_visual_proj, aux_visual_inputs, domain_id))
        context = torch.cat(parts, dim=1)
        start = c.num_actions
        context = context + self.pos_emb[:, start:start + context.shape[1]].to(context.dtype)
        if c.num_soft_prompts:
            prompts = self.soft_prompt_hub(domain_id).view(batch, c.num_soft_prompts, c.hidden_size)
            context = torch.cat([context, prompts.to(context.dtype)], dim=1)
        return context

    def denoise(
        self,
        action_with_noise: torch.Tensor,
        proprio: torch.Tensor,
        t: torch.Tensor,
        context: torch.Tensor,
        domain_id: torch.Tensor | None = None,
        context_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """One step: noisy action [B, N, A], proprio [B, P], t [B] -> clean estimate [B, N, A].

        `context_mask` [B, T_ctx] bool marks the context tokens to attend to (`context_mask()`
        when a view is missing; `flow.pad_context` for a padded context): masked tokens are
        never attended to, so padding leaves the result the unpadded one.
        """
        batch, num_actions = action_with_noise.shape[:2]
        time = timestep_embedding(t, self.config.dim_time).unsqueeze(1).expand(batch, num_actions, -1)
        state = proprio.unsqueeze(1).expand(batch, num_actions, proprio.shape[-1])
        tokens = torch.cat([action_with_noise, state, time], dim=-1)
        if self.config.use_soft_prompt:
            x = self.action_encoder(tokens, domain_id)
        else:
            x = self.action_encoder(tokens)
        x = x + self.pos_emb[:, :num_actions].to(x.dtype)
        x = torch.cat([x, context], dim=1)
        key_mask = None
        if context_mask is not None:
            key_mask = torch.cat([context_mask.new_ones(batch, num_actions), context_mask], dim=1)[:, None, None]
        for block in self.blocks:
            x = block(x, key_mask)
        x = self.norm(x[:, :num_actions])
        if self.config.use_soft_prompt:
            return self.action_decoder(x, domain_id)
        return self.action_decoder(x)

    def forward(
        self,
        vlm_features: torch.Tensor,
        aux_visual_inputs: torch.Tensor,
        action_with_noise: torch.Tensor,
        proprio: torch.Tensor,
        t: torch.Tensor,
        domain_id: torch.Tensor | None = None,
        aux_token_mask: torch.Tensor | None = None,
        main_visual_inputs: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The reference's single call: context and one denoising step."""
        context = self.encode_context(vlm_features, aux_visual_inputs, main_visual_inputs, domain_id)
        main_tokens = 0 if main_visual_inputs is None else main_visual_inputs.shape[1]
        vlm_tokens = min(vlm_features.shape[1], self.vlm_token_budget(aux_visual_inputs.shape[1], main_tokens))
        mask = self.context_mask(aux_token_mask, vlm_tokens, main_tokens)
        return self.denoise(action_with_noise, proprio, t, context, domain_id, mask)
