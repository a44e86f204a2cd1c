"""Action head and flow sampler: reference names/shapes, strict loading, numerics."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from gta_app.policy.action_head import HeadConfig, SoftPromptedTransformer, timestep_embedding
from gta_app.policy.flow import GraphedLoop, denoise_loop, max_context_length, pad_context, sample_actions

torch.set_num_threads(1)

# configs/piper/gtavla_qwen3vl_2b_joint.json of the reference.
OFFICIAL_PIPER_JOINT = {
    "action_mode": "joint", "use_proprio": True, "num_actions": 100, "num_views": 2,
    "hidden_size": 1024, "depth": 24, "num_heads": 16, "mlp_ratio": 4.0, "num_domains": 30,
    "len_soft_prompts": 32, "dim_time": 32, "max_len_seq": 512, "use_hetero_proj": False,
    "use_multilayer_proj": True, "proj_num_layers": 2, "proj_hidden_size": 1536,
    "proj_dropout": 0.1, "use_soft_prompt": False,
}
QWEN3_VL_2B_HIDDEN = 2048

TINY = HeadConfig(
    hidden_size=32, depth=2, num_heads=4, mlp_ratio=2.0, dim_time=8, max_len_seq=40,
    num_actions=8, num_views=2, use_multilayer_proj=True, proj_hidden_size=24,
    use_soft_prompt=False, dim_action=14, dim_proprio=14, feature_dim=16,
)


def expected_keys(*, hidden, depth, mlp, feature, proj_hidden, dim_action, dim_time, max_len):
    """The `transformer.*` keys and shapes `models/transformer.py` produces (no soft prompt,
    two-layer projectors), enumerated by hand from its constructor."""
    keys = {"pos_emb": (1, max_len, hidden), "norm.weight": (hidden,), "norm.bias": (hidden,)}
    for i in range(depth):
        b = f"blocks.{i}."
        keys |= {
            b + "norm1.weight": (hidden,), b + "norm1.bias": (hidden,),
            b + "attn.qkv.weight": (3 * hidden, hidden), b + "attn.qkv.bias": (3 * hidden,),
            b + "attn.proj.weight": (hidden, hidden), b + "attn.proj.bias": (hidden,),
            b + "norm2.weight": (hidden,), b + "norm2.bias": (hidden,),
            b + "mlp.fc1.weight": (mlp, hidden), b + "mlp.fc1.bias": (mlp,),
            b + "mlp.fc2.weight": (hidden, mlp), b + "mlp.fc2.bias": (hidden,),
        }
    for p in ("vlm_proj", "aux_visual_proj"):
        keys |= {
            f"{p}.proj.0.weight": (proj_hidden, feature), f"{p}.proj.0.bias": (proj_hidden,),
            f"{p}.proj.3.weight": (hidden, proj_hidden), f"{p}.proj.3.bias": (hidden,),
        }
    encoder_in = 2 * dim_action + dim_time
    keys |= {
        "action_encoder.weight": (hidden, encoder_in), "action_encoder.bias": (hidden,),
        "action_decoder.weight": (dim_action, hidden), "action_decoder.bias": (dim_action,),
    }
    return keys


def shapes(head: torch.nn.Module) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape) for k, v in head.state_dict().items()}


def meta_head(config: HeadConfig) -> SoftPromptedTransformer:
    with torch.device("meta"):
        return SoftPromptedTransformer(config)


def official_config(**overrides) -> HeadConfig:
    return HeadConfig.from_config(OFFICIAL_PIPER_JOINT | overrides, vlm_dim=QWEN3_VL_2B_HIDDEN)


def test_official_config_builds_the_reference_key_list_on_meta():
    head = meta_head(official_config())
    assert shapes(head) == expected_keys(
        hidden=1024, depth=24, mlp=4096, feature=2048, proj_hidden=1536,
        dim_action=14, dim_time=32, max_len=512,
    )
    assert 300e6 < sum(p.numel() for p in head.parameters()) < 320e6


def test_soft_prompt_and_domain_aware_variants_use_reference_names():
    head = meta_head(official_config(use_soft_prompt=True, use_hetero_proj=True))
    keys = shapes(head)
    assert keys["action_encoder.fc.weight"] == (30, 60 * 1024)
    assert keys["action_encoder.bias.weight"] == (30, 1024)
    assert keys["action_decoder.fc.weight"] == (30, 1024 * 14)
    assert keys["action_decoder.bias.weight"] == (30, 14)
    assert keys["soft_prompt_hub.weight"] == (30, 32 * 1024)
    assert keys["vlm_proj.fc.weight"] == (30, 2048 * 1024)
    assert keys["aux_visual_proj.bias.weight"] == (30, 1024)
    assert not any(k.startswith("vlm_proj.proj") for k in keys)


def test_dual_frequency_and_three_layer_projectors():
    keys = shapes(meta_head(official_config(use_dual_frequency=True, proj_num_layers=3)))
    # hidden1 = int((2048 * 2 + 1536) / 3), hidden2 = int((1536 * 2 + 1024) / 3)
    assert keys["main_visual_proj.proj.0.weight"] == (1877, 2048)
    assert keys["main_visual_proj.proj.3.weight"] == (1365, 1877)
    assert keys["main_visual_proj.proj.6.weight"] == (1024, 1365)
    plain = shapes(meta_head(official_config(use_multilayer_proj=False, proj_hidden_size=None)))
    assert plain["vlm_proj.weight"] == (1024, 2048)
    auto = shapes(meta_head(official_config(proj_hidden_size=None)))
    assert auto["vlm_proj.proj.0.weight"] == (int(math.sqrt(2048 * 1024)), 2048)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"num_heads": 12}, "not divisible by num_heads"),
        ({"proj_num_layers": 4}, "proj_num_layers must be 2 or 3"),
        ({"depth": True}, "'depth' must be an integer"),
        ({"use_soft_prompt": 1}, "'use_soft_prompt' must be true or false"),
        ({"action_mode": "ee3d"}, "unsupported action_mode 'ee3d'"),
        ({"num_actions": 512}, "leaves no room in max_len_seq"),
        ({"proj_dropout": 1.5}, "proj_dropout"),
    ],
)
def test_from_config_rejects_unsupported_values(overrides, message):
    with pytest.raises(ValueError, match=message):
        official_config(**overrides)


def test_from_config_rejects_mismatched_feature_widths_and_applies_reference_defaults():
    with pytest.raises(ValueError, match="one input width"):
        HeadConfig.from_config(OFFICIAL_PIPER_JOINT, vlm_dim=2048, vision_dim=1024)
    defaults = HeadConfig.from_config({}, vlm_dim=2048)
    assert (defaults.use_soft_prompt, defaults.num_actions, defaults.dim_action) == (True, 30, 20)
    assert (official_config().dim_proprio, official_config().aux_views) == (14, 1)


def randomised(config: HeadConfig, seed: int = 0, dtype=torch.float64) -> SoftPromptedTransformer:
    torch.manual_seed(seed)
    head = SoftPromptedTransformer(config).to(dtype)
    with torch.no_grad():
        for parameter in head.parameters():
            parameter.normal_(0.0, 0.3)
    return head


def test_strict_load_of_a_safetensors_checkpoint_round_trips(tmp_path):
    head = randomised(TINY, seed=1, dtype=torch.float32)
    path = tmp_path / "model.safetensors"
    save_file({f"transformer.{k}": v.contiguous() for k, v in head.state_dict().items()}, path)
    tensors = load_file(path)
    loaded = SoftPromptedTransformer(TINY)
    result = loaded.load_state_dict(
        {k.removeprefix("transformer."): v for k, v in tensors.items()}, strict=True
    )
    assert not result.missing_keys and not result.unexpected_keys
    for key, value in head.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    vlm, wrist, proprio = torch.randn(1, 12, 16), torch.randn(1, 5, 16), torch.randn(1, 14)
    args = dict(steps=3, generator=torch.Generator().manual_seed(3))
    first = sample_actions(head, vlm, wrist, proprio, **args)
    args["generator"] = torch.Generator().manual_seed(3)
    assert torch.equal(sample_actions(loaded, vlm, wrist, proprio, **args), first)


# ------------------------------------------------------------------ plain reference


def plain_reference_forward(head, vlm, aux, action, proprio, t, domain_id=None):
    """`SoftPromptedTransformer.forward` of the reference written out step by step,
    with explicit softmax attention, reading the weights from the state dict."""
    c = head.config
    w = head.state_dict()
    b, n = action.shape[:2]

    def linear(x, name):
        if c.use_soft_prompt and name in ("action_encoder", "action_decoder"):
            out = w[f"{name}.bias.weight"].shape[1]
            weight = w[f"{name}.fc.weight"][domain_id].view(b, -1, out)
            return x @ weight + w[f"{name}.bias.weight"][domain_id].view(b, 1, out)
        return x @ w[f"{name}.weight"].T + w[f"{name}.bias"]

    def layer_norm(x, name):
        return F.layer_norm(x, (x.shape[-1],), w[f"{name}.weight"], w[f"{name}.bias"])

    def project(x, name):
        x = F.gelu(linear(x, f"{name}.proj.0"), approximate="tanh")
        return linear(x, f"{name}.proj.3")

    half = c.dim_time // 2
    freqs = torch.exp(-math.log(100) * torch.arange(half, dtype=t.dtype) / half)
    time = torch.cat([torch.cos(t[:, None] * freqs), torch.sin(t[:, None] * freqs)], dim=-1)
    tokens = torch.cat([action, proprio[:, None].expand(b, n, -1), time[:, None].expand(b, n, -1)], -1)
    x = linear(tokens, "action_encoder")
    budget = c.max_len_seq - n - aux.shape[1]
    x = torch.cat([x, project(vlm[:, :budget], "vlm_proj"), project(aux, "aux_visual_proj")], dim=1)
    x = x + w["pos_emb"][:, : x.shape[1]]
    if c.num_soft_prompts:
        x = torch.cat([x, w["soft_prompt_hub.weight"][domain_id].view(b, c.num_soft_prompts, -1)], 1)
    heads, dim = c.num_heads, c.hidden_size
    for i in range(c.depth):
        p = f"blocks.{i}."
        qkv = linear(layer_norm(x, p + "norm1"), p + "attn.qkv")
        q, k, v = qkv.view(b, -1, 3, heads, dim // heads).permute(2, 0, 3, 1, 4)
        attention = torch.softmax(q @ k.transpose(-2, -1) / math.sqrt(dim // heads), dim=-1)
        mixed = (attention @ v).transpose(1, 2).reshape(b, -1, dim)
        x = x + linear(mixed, p + "attn.proj")
        hidden = F.gelu(linear(layer_norm(x, p + "norm2"), p + "mlp.fc1"), approximate="tanh")
        x = x + linear(hidden, p + "mlp.fc2")
    return linear(layer_norm(x[:, :n], "norm"), "action_decoder")


def plain_reference_sample(head, vlm, aux, proprio, noise, steps, zeroed=(), domain_id=None):
    """`_generate_actions_diffusion` of the reference: full forward at every step."""
    action = torch.zeros_like(noise)
    for i in range(steps, 0, -1):
        t = torch.full((noise.shape[0],), i / steps, dtype=noise.dtype)
        x_t = noise * t.view(-1, 1, 1) + action * (1 - t).view(-1, 1, 1)
        x_t = x_t.clone()
        x_t[..., list(zeroed)] = 0.0
        action = plain_reference_forward(head, vlm, aux, x_t, proprio, t, domain_id)
    return action


def inputs(batch=2, vlm_tokens=20, wrist_tokens=5, seed=7, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(batch, vlm_tokens, 16, generator=g, dtype=dtype),
            torch.randn(batch, wrist_tokens, 16, generator=g, dtype=dtype),
            torch.randn(batch, 14, generator=g, dtype=dtype))


def reference_noise(config: HeadConfig, batch: int, seed: int, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, config.num_actions, config.dim_action, generator=g).to(dtype)


@pytest.mark.parametrize("steps", [1, 10])
def test_sampler_equals_the_plain_reference_loop(steps):
    head = randomised(TINY)
    vlm, wrist, proprio = inputs()
    got = sample_actions(head, vlm, wrist, proprio, steps=steps, generator=torch.Generator().manual_seed(5))
    want = plain_reference_sample(head, vlm, wrist, proprio, reference_noise(TINY, 2, 5), steps)
    assert got.shape == (2, TINY.num_actions, TINY.dim_action)
    torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-9)


def test_sampler_with_soft_prompts_and_zeroed_channels_equals_the_plain_reference():
    config = dataclasses.replace(TINY, use_soft_prompt=True, len_soft_prompts=3, num_domains=4,
                                 dim_action=20, dim_proprio=20)
    head = randomised(config, seed=2)
    vlm, wrist, _ = inputs(seed=8)
    proprio = torch.randn(2, 20, dtype=torch.float64)
    domain = torch.tensor([1, 3])
    got = sample_actions(head, vlm, wrist, proprio, generator=torch.Generator().manual_seed(9),
                         zeroed_channels=(9, 19), domain_id=domain)
    want = plain_reference_sample(head, vlm, wrist, proprio, reference_noise(config, 2, 9), 10,
                                  zeroed=(9, 19), domain_id=domain)
    torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="domain_id"):
        sample_actions(head, vlm, wrist, proprio)


@pytest.mark.parametrize("vlm_tokens", [1, 20, 60])
def test_a_context_padded_to_the_full_length_with_its_key_mask_gives_the_same_chunk(vlm_tokens):
    """What lets one captured loop serve a thought of any length, soft prompts included."""
    config = dataclasses.replace(TINY, use_soft_prompt=True, len_soft_prompts=3, num_domains=4,
                                 dim_action=20, dim_proprio=20)
    head = randomised(config, seed=2)
    vlm, wrist, _ = inputs(vlm_tokens=vlm_tokens, seed=8)
    proprio = torch.randn(2, 20, dtype=torch.float64)
    domain = torch.tensor([1, 3])
    runs = [sample_actions(head, vlm, wrist, proprio, generator=torch.Generator().manual_seed(9), domain_id=domain,
                           zeroed_channels=(9, 19), pad=pad) for pad in (False, True)]
    torch.testing.assert_close(runs[1], runs[0], rtol=1e-9, atol=1e-9)
    padded, mask = pad_context(torch.ones(2, 7, 3), max_context_length(head))
    assert padded.shape == (2, config.max_len_seq - config.num_actions + 3, 3) and mask.sum().item() == 14
    assert not padded[:, 7:].any()


def test_a_graphed_loop_keeps_its_buffers_and_computes_what_the_loop_does():
    head = randomised(TINY, seed=3)
    loop = GraphedLoop()
    outputs = []
    for vlm_tokens in (20, 7):  # thoughts of two lengths, one padded shape
        vlm, wrist, proprio = inputs(vlm_tokens=vlm_tokens, seed=vlm_tokens)
        runs = [sample_actions(head, vlm, wrist, proprio, generator=torch.Generator().manual_seed(4), pad=True,
                               loop=each) for each in (denoise_loop, loop)]
        torch.testing.assert_close(runs[1], runs[0], rtol=0, atol=0)
        outputs.append(runs[1])
    assert not torch.equal(outputs[0], outputs[1]) and not loop.captured  # the CPU has nothing to capture
    vlm, wrist, proprio = inputs(batch=1)
    with pytest.raises(ValueError, match="shapes and settings of its capture"):
        sample_actions(head, vlm, wrist, proprio, pad=True, loop=loop)


def test_sampler_is_deterministic_per_seed_and_float32_matches_float64():
    head = randomised(TINY, seed=3)
    vlm, wrist, proprio = inputs(seed=4)
    runs = [sample_actions(head, vlm, wrist, proprio, generator=torch.Generator().manual_seed(s))
            for s in (11, 11, 12)]
    assert torch.equal(runs[0], runs[1])
    assert not torch.allclose(runs[0], runs[2])
    single = sample_actions(head.float(), vlm, wrist, proprio, generator=torch.Generator().manual_seed(11))
    assert single.dtype == torch.float32
    torch.testing.assert_close(single.double(), runs[0], rtol=1e-4, atol=1e-4)


def test_vlm_tokens_beyond_the_sequence_budget_are_ignored():
    head = randomised(TINY, seed=4)
    wrist_tokens = 5
    budget = head.vlm_token_budget(wrist_tokens)
    assert budget == TINY.max_len_seq - TINY.num_actions - wrist_tokens
    vlm, wrist, proprio = inputs(vlm_tokens=budget + 6, wrist_tokens=wrist_tokens)

    def run(features):
        return sample_actions(head, features, wrist, proprio, steps=2,
                              generator=torch.Generator().manual_seed(0))

    base = run(vlm)
    tail_changed = vlm.clone()
    tail_changed[:, budget:] = 100.0
    assert torch.equal(run(tail_changed), base)
    last_kept = vlm.clone()
    last_kept[:, budget - 1] += 1.0
    assert not torch.allclose(run(last_kept), base)
    assert torch.equal(run(vlm[:, :budget]), base)


def test_too_many_visual_tokens_and_bad_shapes_are_rejected():
    head = randomised(TINY)
    vlm, _, proprio = inputs()
    too_many = torch.randn(2, TINY.max_len_seq - TINY.num_actions + 1, 16, dtype=torch.float64)
    with pytest.raises(ValueError, match="exceed max_len_seq"):
        sample_actions(head, vlm, too_many, proprio)
    with pytest.raises(ValueError, match=r"wrist|aux_visual_inputs must be \[2, T, 16\]"):
        sample_actions(head, vlm, torch.randn(2, 5, 15, dtype=torch.float64), proprio)
    with pytest.raises(ValueError, match=r"proprio must be \[2, 14\]"):
        sample_actions(head, vlm, vlm[:, :5], proprio[:, :7])
    with pytest.raises(ValueError, match="steps must be >= 1"):
        sample_actions(head, vlm, vlm[:, :5], proprio, steps=0)


def test_context_is_computed_once_per_call():
    head = randomised(TINY)
    vlm, wrist, proprio = inputs()
    calls = []
    handle = head.vlm_proj.register_forward_hook(lambda *_: calls.append(1))
    sample_actions(head, vlm, wrist, proprio, steps=10)
    handle.remove()
    assert len(calls) == 1


def test_denoise_loop_runs_on_given_noise_without_randomness():
    head = randomised(TINY)
    vlm, wrist, proprio = inputs()
    context = head.encode_context(vlm, wrist)
    noise = reference_noise(TINY, 2, 1)
    with torch.inference_mode():
        first = denoise_loop(head, context, proprio, noise)
        torch.manual_seed(123)
        assert torch.equal(denoise_loop(head, context, proprio, noise), first)


def test_time_embedding_is_cos_then_sin_with_max_period_100():
    t = torch.tensor([0.0, 0.5], dtype=torch.float64)
    embedding = timestep_embedding(t, 32)
    assert embedding.shape == (2, 32)
    assert torch.equal(embedding[0, :16], torch.ones(16, dtype=torch.float64))
    assert torch.equal(embedding[0, 16:], torch.zeros(16, dtype=torch.float64))
    k = 5
    frequency = 100.0 ** (-k / 16)
    assert embedding[1, k].item() == pytest.approx(math.cos(0.5 * frequency), abs=1e-12)
    assert embedding[1, 16 + k].item() == pytest.approx(math.sin(0.5 * frequency), abs=1e-12)
    assert timestep_embedding(t, 7)[:, -1].abs().max() == 0


def test_a_bf16_head_casts_its_inputs_and_stays_close_to_float64():
    vlm, wrist, proprio = inputs(seed=4)
    want = plain_reference_sample(randomised(TINY, seed=3), vlm, wrist, proprio, reference_noise(TINY, 2, 11), 10)
    head = randomised(TINY, seed=3).to(torch.bfloat16)
    got = sample_actions(head, vlm, wrist, proprio, generator=torch.Generator().manual_seed(11))
    assert got.dtype == torch.bfloat16
    assert (got.double() - want).abs().max() < 0.02 * want.abs().max()
