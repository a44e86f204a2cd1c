"""Flow-matching sampling for the action head (`generate_actions` of the reference).

Training mixes x_t = t * noise + (1 - t) * action with t = 1 pure noise, and the head
predicts the clean action. Inference (`models/modeling_xvla.py`): draw the noise once,
start from a zero estimate, and for i = steps .. 1 with t = i / steps feed
x_t = t * noise + (1 - t) * estimate to the head; the last estimate is the chunk.

The context (projected VLM and wrist tokens) is computed once per call; `denoise_loop`
then runs only the transformer, on tensors whose shapes depend on nothing but the
batch, so it can be captured in a CUDA graph or compiled.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from gta_app.policy.action_head import SoftPromptedTransformer

DEFAULT_STEPS = 10


def draw_noise(
    head: SoftPromptedTransformer,
    batch: int,
    *,
    generator: torch.Generator | None,
    device: torch.device,
    dtype: torch.dtype,
) -> torch.Tensor:
    """The one noise draw of a call, [B, num_actions, dim_action].

    Drawn in float32 on the generator's device and then moved, so a seed gives the
    same chunk whether the head runs on the CPU or a GPU.
    """
    shape = (batch, head.config.num_actions, head.config.dim_action)
    source = generator.device if generator is not None else torch.device("cpu")
    noise = torch.randn(shape, generator=generator, device=source, dtype=torch.float32)
    return noise.to(device=device, dtype=dtype)


def zero_mask(zeroed_channels: Sequence[int], dim_action: int, device: torch.device) -> torch.Tensor | None:
    """A [dim_action] bool mask of the channels to zero, built before any graph capture."""
    if not zeroed_channels:
        return None
    mask = torch.zeros(dim_action, dtype=torch.bool)
    mask[list(zeroed_channels)] = True
    return mask.to(device)


def denoise_loop(
    head: SoftPromptedTransformer,
    context: torch.Tensor,
    proprio: torch.Tensor,
    noise: torch.Tensor,
    *,
    steps: int = DEFAULT_STEPS,
    mask: torch.Tensor | None = None,
    domain_id: torch.Tensor | None = None,
    attn_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """The `steps` head calls of one sample; returns the last clean estimate.

    t is built in the head's dtype as the reference does. Channels set in `mask`
    (from `zero_mask`) are zero in every x_t (the ee6d space's `preprocess`). Nothing
    here copies between host and device, so the loop can be captured as a CUDA graph.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    batch = noise.shape[0]
    estimate = torch.zeros_like(noise)
    for i in range(steps, 0, -1):
        t = torch.full((batch,), i / steps, device=noise.device, dtype=noise.dtype)
        x_t = noise * t.view(-1, 1, 1) + estimate * (1 - t).view(-1, 1, 1)
        if mask is not None:
            x_t = x_t.masked_fill(mask, 0.0)
        estimate = head.denoise(x_t, proprio, t, context, domain_id, attn_mask)
    return estimate


@torch.inference_mode()
def sample_actions(
    head: SoftPromptedTransformer,
    vlm_features: torch.Tensor,
    wrist_features: torch.Tensor,
    proprio: torch.Tensor,
    *,
    steps: int = DEFAULT_STEPS,
    generator: torch.Generator | None = None,
    zeroed_channels: Sequence[int] = (),
    main_features: torch.Tensor | None = None,
    domain_id: torch.Tensor | None = None,
    aux_token_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """One chunk of raw actions [B, num_actions, dim_action] in the head's dtype.

    vlm_features [B, T_vlm, D] (cached reasoning features; truncated to the budget),
    wrist_features [B, T_wrist, D] (merged vision-tower tokens), proprio [B, dim_proprio]
    (the action space's `normalize_proprio`). main_features [B, T_main, D] is the current
    primary view (dual-frequency heads); aux_token_mask [B, T_wrist] is False on the tokens
    of a missing view (padded with zeros). Pass the action space's
    `zeroed_channels`, then its `postprocess` on the result.
    """
    parameter = next(head.parameters())
    device, dtype = parameter.device, parameter.dtype
    if proprio.shape != (vlm_features.shape[0], head.config.dim_proprio):
        raise ValueError(
            f"proprio must be [{vlm_features.shape[0]}, {head.config.dim_proprio}], got {tuple(proprio.shape)}"
        )

    def cast(x: torch.Tensor | None) -> torch.Tensor | None:
        return None if x is None else x.to(device=device, dtype=dtype)

    context = head.encode_context(cast(vlm_features), cast(wrist_features), cast(main_features), domain_id)
    noise = draw_noise(head, proprio.shape[0], generator=generator, device=device, dtype=dtype)
    mask = zero_mask(zeroed_channels, head.config.dim_action, device)
    main_tokens = 0 if main_features is None else main_features.shape[1]
    vlm_tokens = min(vlm_features.shape[1], head.vlm_token_budget(wrist_features.shape[1], main_tokens))
    keep = None if aux_token_mask is None else head.attention_mask(aux_token_mask.to(device), vlm_tokens, main_tokens)
    return denoise_loop(head, context, cast(proprio), noise, steps=steps, mask=mask, domain_id=domain_id,
                        attn_mask=keep)
