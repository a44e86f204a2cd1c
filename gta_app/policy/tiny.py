"""A tiny, seeded GTA-VLA checkpoint in the official on-disk format.

It has the layout of a real one (a `gtavla` config.json, `vlm.` / `transformer.` tensors
in safetensors, the embedding resized to the tokenizer plus the 12 CoT tokens) next to a
base-model directory like `Qwen3-VL-2B-Instruct` (config.json, tokenizer files,
preprocessor_config.json), so tests, benchmarks and `gta-app run --sim` go through the
same loader a downloaded checkpoint does. Weights are random: the CoT it decodes is noise.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers
from transformers import AutoTokenizer, Qwen3VLConfig, Qwen3VLForConditionalGeneration

from gta_app.policy.action_head import HeadConfig, SoftPromptedTransformer
from gta_app.policy.checkpoint import save_checkpoint
from gta_app.policy.cot import COT_TOKENS

FORMAT_VERSION = 1  # bump whenever what `write_tiny_checkpoint` writes changes

# The Qwen2/Qwen3 added tokens in their base-tokenizer order (ids 151643.. in the real one).
QWEN_SPECIAL_TOKENS: tuple[str, ...] = (
    "<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>",
    "<|box_start|>", "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>",
    "<|vision_end|>", "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>",
)
QWEN_PLAIN_ADDED_TOKENS: tuple[str, ...] = (
    "<tool_call>", "</tool_call>", "<|fim_prefix|>", "<|fim_middle|>", "<|fim_suffix|>",
    "<|fim_pad|>", "<|repo_name|>", "<|file_sep|>", "<tool_response>", "</tool_response>",
    "<think>", "</think>",
)
BYTE_VOCAB = 256  # byte-level BPE without merges: one token per byte
PADDED_VOCAB = 320  # the base config's vocab_size is padded past the tokenizer, as in Qwen's

# Piper-like joint statistics (rad, and metres for the gripper), inside the hardware limits.
TINY_NORM_STATS: dict[str, Any] = {
    "q01": [-1.2, 0.25, -2.2, -0.9, -0.95, -1.4, 0.0],
    "q99": [1.2, 2.6, -0.3, 0.9, 0.95, 1.4, 0.07],
    "joint_indices": [0, 1, 2, 3, 4, 5, 6],
    "num_frames": 30000,
    "num_episodes": 100,
}


def _token_id(name: str) -> int:
    return BYTE_VOCAB + QWEN_SPECIAL_TOKENS.index(name)


def tiny_vlm_config() -> Qwen3VLConfig:
    """Qwen3-VL with 4 decoder layers, vision patch 16 / merge 2 / temporal 2."""
    return Qwen3VLConfig(
        text_config={
            "vocab_size": PADDED_VOCAB,
            "hidden_size": 64,
            "intermediate_size": 128,
            "num_hidden_layers": 4,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "head_dim": 16,
            "max_position_embeddings": 4096,
            "rope_parameters": {
                "rope_type": "default",
                "rope_theta": 5_000_000.0,
                "mrope_section": [2, 3, 3],  # sums to head_dim / 2
                "mrope_interleaved": True,
            },
            "tie_word_embeddings": True,
            # Wider than Qwen's 0.02 so the random layers move the residual stream away
            # from the tied input embedding and greedy decoding does not just repeat it.
            "initializer_range": 0.3,
        },
        vision_config={
            "depth": 2,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_heads": 2,
            "out_hidden_size": 64,
            "patch_size": 16,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "num_position_embeddings": 256,
            "deepstack_visual_indexes": [0],
        },
        image_token_id=_token_id("<|image_pad|>"),
        video_token_id=_token_id("<|video_pad|>"),
        vision_start_token_id=_token_id("<|vision_start|>"),
        vision_end_token_id=_token_id("<|vision_end|>"),
        tie_word_embeddings=True,
    )


def tiny_gtavla_config(action_mode: str = "joint") -> dict[str, Any]:
    """config.json of the checkpoint: the reference's Piper joint config, scaled down."""
    config = {
        "_name_or_path": "gtavla",
        "model_type": "gtavla",
        "architectures": ["GTAVLA"],
        "vlm_backbone_type": "qwen3_vl",
        "qwen3_pretrained": "tiny-qwen3-vl",
        "qwen3_torch_dtype": "float32",
        "qwen3_use_flash_attn": False,
        "vlm_use_multi_layer": True,
        "vlm_multi_layer_indices": [-4, -3, -2, -1],
        "action_mode": action_mode,
        "use_proprio": True,
        "num_actions": 32,
        "num_views": 2,
        "hidden_size": 64,
        "depth": 2,
        "num_heads": 4,
        "mlp_ratio": 4.0,
        "num_domains": 30,
        "len_soft_prompts": 32,
        "dim_time": 32,
        "max_len_seq": 208,
        "use_hetero_proj": False,
        "use_multilayer_proj": True,
        "proj_num_layers": 2,
        "proj_hidden_size": 96,
        "proj_dropout": 0.1,
        "use_soft_prompt": False,
        "use_cot_training": True,
        "cot_max_length": 24,
        "cot_coord_scale": 1000,
        "cot_gripper_future_steps": 5,
        "use_dual_frequency": False,
        # Views resized to 256x256 (64 tokens, as the data pipeline's meta key does), so the
        # tiny head's short sequence fits and the CPU runs stay fast.
        "resize_short_side": 256,
    }
    if action_mode == "joint":
        config["joint_norm_stats"] = TINY_NORM_STATS
    return config


PREPROCESSOR_CONFIG: dict[str, Any] = {
    "image_processor_type": "Qwen2VLImageProcessorFast",
    "processor_class": "Qwen3VLProcessor",
    "do_resize": True,
    "do_rescale": True,
    "rescale_factor": 1 / 255,
    "do_normalize": True,
    "do_convert_rgb": True,
    "image_mean": [0.5, 0.5, 0.5],
    "image_std": [0.5, 0.5, 0.5],
    "patch_size": 16,
    "temporal_patch_size": 2,
    "merge_size": 2,
    "size": {"shortest_edge": 65536, "longest_edge": 16777216},
}


def _write_tokenizer(base_dir: Path) -> None:
    """Byte-level BPE over the 256 bytes plus Qwen's added tokens, loadable as Qwen2Tokenizer."""
    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())
    tokenizer = Tokenizer(models.BPE(vocab={ch: i for i, ch in enumerate(alphabet)}, merges=[]))
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    tokenizer.decoder = decoders.ByteLevel()
    tokenizer.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in QWEN_SPECIAL_TOKENS])
    tokenizer.add_tokens([AddedToken(t, special=False, normalized=False) for t in QWEN_PLAIN_ADDED_TOKENS])
    tokenizer.save(str(base_dir / "tokenizer.json"))
    config = {
        "tokenizer_class": "Qwen2Tokenizer",
        "bos_token": None,
        "eos_token": "<|im_end|>",
        "pad_token": "<|endoftext|>",
        "unk_token": None,
        "model_max_length": 262144,
        "additional_special_tokens": list(QWEN_SPECIAL_TOKENS[1:]),
    }
    (base_dir / "tokenizer_config.json").write_text(json.dumps(config, indent=2))


def _write_json(path: Path, value: Any) -> None:
    path.write_text(json.dumps(value, indent=2, sort_keys=True))


def write_tiny_checkpoint(
    out_dir: str | Path, seed: int = 0, *, action_mode: str = "joint", overrides: Mapping[str, Any] | None = None,
    vlm_config: Qwen3VLConfig | None = None,
) -> tuple[Path, Path]:
    """Write `out_dir/ckpt-0` and `out_dir/base-model`; returns (checkpoint_dir, base_model_dir).

    `action_mode` is `joint` (the released Piper layout, with norm stats) or `ee6d`;
    `overrides` replace config.json keys (e.g. `use_soft_prompt`, `num_views`), and the
    weights are made for the result; `vlm_config` replaces `tiny_vlm_config()` (same tokens).
    """
    out_dir = Path(out_dir)
    checkpoint_dir, base_dir = out_dir / "ckpt-0", out_dir / "base-model"
    base_dir.mkdir(parents=True, exist_ok=True)

    vlm_config = vlm_config or tiny_vlm_config()
    vlm_config.save_pretrained(str(base_dir))
    _write_json(base_dir / "preprocessor_config.json", PREPROCESSOR_CONFIG)
    _write_tokenizer(base_dir)
    config = tiny_gtavla_config(action_mode) | dict(overrides or {})

    tokenizer = AutoTokenizer.from_pretrained(str(base_dir), local_files_only=True)
    if config["use_cot_training"]:
        tokenizer.add_special_tokens({"extra_special_tokens": list(COT_TOKENS)}, replace_extra_special_tokens=False)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        vlm = Qwen3VLForConditionalGeneration(vlm_config)
        if config["use_cot_training"]:
            vlm.resize_token_embeddings(len(tokenizer), mean_resizing=False)
        text = vlm_config.text_config
        head_config = HeadConfig.from_config(
            config, vlm_dim=text.hidden_size, vision_dim=vlm_config.vision_config.out_hidden_size
        )
        head = SoftPromptedTransformer(head_config)
        # Small output weights, as the reference initialises its decoder, keep the
        # random head's chunks inside the normalised range instead of saturating.
        decoder = head.action_decoder
        torch.nn.init.normal_(decoder.fc.weight if head_config.use_soft_prompt else decoder.weight, std=0.02)
        torch.nn.init.zeros_(decoder.bias.weight if head_config.use_soft_prompt else decoder.bias)
    save_checkpoint(checkpoint_dir, config, vlm, head)
    return checkpoint_dir, base_dir


def tiny_cache_key(seed: int) -> str:
    """Hash of everything that determines the tiny checkpoint's content."""
    spec = {
        "format": FORMAT_VERSION,
        "seed": seed,
        "vlm": tiny_vlm_config().to_dict(),
        "gtavla": tiny_gtavla_config(),
        "preprocessor": PREPROCESSOR_CONFIG,
        "tokens": [QWEN_SPECIAL_TOKENS, QWEN_PLAIN_ADDED_TOKENS, COT_TOKENS],
        "torch": torch.__version__,
    }
    spec["vlm"].pop("transformers_version", None)
    return hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()[:16]


def default_cache_root() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "gta-app"


def cached_tiny_checkpoint(seed: int = 0, cache_root: str | Path | None = None) -> tuple[Path, Path]:
    """The tiny checkpoint under `<cache>/tiny-<hash>`, written once and then reused.

    Written into a temporary sibling and renamed into place, so a reader never sees a
    half-written directory and two processes racing both end with a complete one.
    """
    root = Path(cache_root) if cache_root is not None else default_cache_root()
    target = root / f"tiny-{tiny_cache_key(seed)}"
    if not (target / "ckpt-0" / "model.safetensors").is_file():
        root.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=".tiny-", dir=root))
        try:
            write_tiny_checkpoint(staging, seed=seed)
            os.replace(staging, target)
        except OSError:
            if not (target / "ckpt-0" / "model.safetensors").is_file():
                raise
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    return target / "ckpt-0", target / "base-model"
