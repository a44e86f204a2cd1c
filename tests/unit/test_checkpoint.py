"""Checkpoint loading: the official layout loads exactly, and every bad directory says why."""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from gta_app.policy.checkpoint import CheckpointError, load_checkpoint
from gta_app.policy.cot import COT_TOKENS
from gta_app.policy.tiny import cached_tiny_checkpoint, write_tiny_checkpoint

torch.set_num_threads(1)


@pytest.fixture
def copy_of(tiny_checkpoint: tuple[Path, Path], tmp_path: Path) -> tuple[Path, Path]:
    """A private copy of the tiny checkpoint that a test may damage."""
    checkpoint_dir, base_dir = tiny_checkpoint
    return (Path(shutil.copytree(checkpoint_dir, tmp_path / "ckpt-0")),
            Path(shutil.copytree(base_dir, tmp_path / "base-model")))


def weights(checkpoint_dir: Path) -> dict[str, torch.Tensor]:
    return load_file(str(checkpoint_dir / "model.safetensors"))


def rewrite(checkpoint_dir: Path, tensors: dict[str, torch.Tensor]) -> None:
    save_file(tensors, str(checkpoint_dir / "model.safetensors"), metadata={"format": "pt"})


def edit_config(path: Path, **changes: object) -> None:
    config = json.loads(path.read_text())
    config.update(changes)
    path.write_text(json.dumps(config))


def test_loads_every_tensor_exactly(tiny_checkpoint):
    checkpoint_dir, base_dir = tiny_checkpoint
    loaded = load_checkpoint(checkpoint_dir, base_dir)
    stored = weights(checkpoint_dir)
    model = {f"vlm.{k}": v for k, v in loaded.vlm.state_dict().items()}
    model.update({f"transformer.{k}": v for k, v in loaded.head.state_dict().items()})
    assert set(stored) == set(model) - {"vlm.lm_head.weight"}
    for key, tensor in stored.items():
        assert torch.equal(model[key], tensor), key
    # Tied output head, as in Qwen3-VL-2B: the file has no lm_head, the model shares the embedding.
    assert loaded.vlm.lm_head.weight.data_ptr() == loaded.vlm.model.language_model.embed_tokens.weight.data_ptr()
    assert loaded.wrist_visual is loaded.vlm.model.visual  # one device: one shared tower
    assert loaded.vlm.dtype == torch.float32 and not loaded.vlm.training and not loaded.head.training


def test_cot_tokens_are_appended_in_the_official_order(tiny_checkpoint):
    loaded = load_checkpoint(*tiny_checkpoint)
    tokenizer = loaded.tokenizer
    rows = loaded.vlm.model.language_model.embed_tokens.weight.shape[0]
    assert len(tokenizer) == rows
    ids = tokenizer.convert_tokens_to_ids(list(COT_TOKENS))
    assert ids == list(range(rows - len(COT_TOKENS), rows))
    text = "<|cot_start|><|pick_start|>cube<|box_start|>(1,2),(3,4)<|box_end|><|pick_end|>\n<|cot_end|>"
    encoded = tokenizer(text, add_special_tokens=False)["input_ids"]
    assert encoded[0] == ids[0] and encoded[1] == ids[4] and encoded[-1] == ids[1]
    assert tokenizer.decode(encoded, skip_special_tokens=False) == text


def test_sharded_checkpoint_with_index_loads_the_same(copy_of, tiny_checkpoint):
    checkpoint_dir, base_dir = copy_of
    tensors = weights(checkpoint_dir)
    (checkpoint_dir / "model.safetensors").unlink()
    keys = sorted(tensors)
    shards = {"model-00001-of-00002.safetensors": keys[::2], "model-00002-of-00002.safetensors": keys[1::2]}
    for name, shard_keys in shards.items():
        save_file({k: tensors[k] for k in shard_keys}, str(checkpoint_dir / name), metadata={"format": "pt"})
    index = {"metadata": {}, "weight_map": {k: name for name, ks in shards.items() for k in ks}}
    (checkpoint_dir / "model.safetensors.index.json").write_text(json.dumps(index))
    sharded = load_checkpoint(checkpoint_dir, base_dir)
    single = load_checkpoint(*tiny_checkpoint)
    for (key, a), (_, b) in zip(sharded.vlm.state_dict().items(), single.vlm.state_dict().items()):
        assert torch.equal(a, b), key


def test_dtype_applies_to_weights_but_rope_frequencies_stay_fp32(tiny_checkpoint):
    loaded = load_checkpoint(*tiny_checkpoint, dtype=torch.bfloat16)
    assert loaded.vlm.model.language_model.layers[0].mlp.up_proj.weight.dtype == torch.bfloat16
    assert next(loaded.head.parameters()).dtype == torch.bfloat16
    assert loaded.vlm.model.language_model.rotary_emb.inv_freq.dtype == torch.float32


def test_checkpoint_id_follows_the_content(copy_of, tiny_checkpoint):
    first = load_checkpoint(*tiny_checkpoint).checkpoint_id
    assert first == load_checkpoint(*copy_of).checkpoint_id
    assert first.startswith("ckpt-0@")
    edit_config(copy_of[0] / "config.json", cot_max_length=16)
    assert load_checkpoint(*copy_of).checkpoint_id != first


def test_tiny_writer_is_deterministic_and_cached(tmp_path):
    a, _ = write_tiny_checkpoint(tmp_path / "a", seed=3)
    b, _ = write_tiny_checkpoint(tmp_path / "b", seed=3)
    c, _ = write_tiny_checkpoint(tmp_path / "c", seed=4)
    blob = (a / "model.safetensors").read_bytes()
    assert blob == (b / "model.safetensors").read_bytes()
    assert blob != (c / "model.safetensors").read_bytes()
    cached, base = cached_tiny_checkpoint(3, cache_root=tmp_path / "cache")
    assert cached.parent.name.startswith("tiny-") and base.parent == cached.parent
    assert (cached / "model.safetensors").read_bytes() == blob
    stamp = (cached / "model.safetensors").stat().st_mtime_ns
    assert cached_tiny_checkpoint(3, cache_root=tmp_path / "cache")[0] == cached
    assert (cached / "model.safetensors").stat().st_mtime_ns == stamp
    assert cached_tiny_checkpoint(4, cache_root=tmp_path / "cache")[0] != cached


def test_tiny_layout_is_the_official_one(tiny_checkpoint):
    checkpoint_dir, base_dir = tiny_checkpoint
    config = json.loads((checkpoint_dir / "config.json").read_text())
    assert config["model_type"] == "gtavla" and config["architectures"] == ["GTAVLA"]
    assert config["vlm_backbone_type"] == "qwen3_vl" and config["action_mode"] == "joint"
    for name in ("config.json", "tokenizer.json", "tokenizer_config.json", "preprocessor_config.json"):
        assert (base_dir / name).is_file()
    with safe_open(str(checkpoint_dir / "model.safetensors"), "pt") as handle:
        prefixes = {key.split(".")[0] for key in handle.keys()}
    assert prefixes == {"vlm", "transformer"}
    text = json.loads((base_dir / "config.json").read_text())["text_config"]
    assert text["num_hidden_layers"] >= 4
    assert sum(text["rope_parameters"]["mrope_section"]) == text["head_dim"] // 2
    stats = config["joint_norm_stats"]
    lower = [-2.6179939, 0.0, -2.9670597, -1.7453292, -1.2217305, -2.0943951, 0.0]
    upper = [2.6179939, 3.1415926, 0.0, 1.7453292, 1.2217305, 2.0943951, 0.07]
    for lo, q01, q99, hi in zip(lower, stats["q01"], stats["q99"], upper):
        assert lo <= q01 < q99 <= hi


# ----------------------------------------------------------------------------- errors


def test_wrong_model_type(copy_of):
    edit_config(copy_of[0] / "config.json", model_type="llava")
    with pytest.raises(CheckpointError, match=r"model_type is 'llava', expected 'gtavla'"):
        load_checkpoint(*copy_of)


def test_florence_backbone_is_refused(copy_of):
    edit_config(copy_of[0] / "config.json", vlm_backbone_type="florence2")
    with pytest.raises(CheckpointError, match="only 'qwen3_vl'"):
        load_checkpoint(*copy_of)


def test_missing_checkpoint_dir_and_config(copy_of, tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nowhere", copy_of[1])
    (copy_of[0] / "config.json").unlink()
    with pytest.raises(CheckpointError, match=r"config\.json is missing"):
        load_checkpoint(*copy_of)


def test_corrupt_config_json(copy_of):
    (copy_of[0] / "config.json").write_text("{ not json")
    with pytest.raises(CheckpointError, match="cannot read"):
        load_checkpoint(*copy_of)


def test_base_model_dir_missing_or_incomplete(copy_of, tmp_path):
    checkpoint_dir, base_dir = copy_of
    with pytest.raises(CheckpointError, match="base model directory .* does not exist"):
        load_checkpoint(checkpoint_dir, tmp_path / "no-base")
    (base_dir / "preprocessor_config.json").unlink()
    (base_dir / "tokenizer.json").unlink()
    with pytest.raises(CheckpointError, match=r"lacks preprocessor_config\.json, tokenizer\.json"):
        load_checkpoint(checkpoint_dir, base_dir)


def test_base_model_of_another_family(copy_of):
    edit_config(copy_of[1] / "config.json", model_type="qwen2_vl")
    with pytest.raises(CheckpointError, match="expected 'qwen3_vl'"):
        load_checkpoint(*copy_of)


def test_torch_pickle_is_refused_without_being_opened(copy_of, monkeypatch):
    checkpoint_dir, _ = copy_of
    (checkpoint_dir / "model.safetensors").unlink()
    (checkpoint_dir / "pytorch_model.bin").write_bytes(b"\x80\x04not really a pickle")

    def no_torch_load(*args, **kwargs):
        raise AssertionError("torch.load must never be called")

    monkeypatch.setattr(torch, "load", no_torch_load)
    with pytest.raises(CheckpointError, match=r"torch pickle weights \(pytorch_model\.bin\).*safetensors"):
        load_checkpoint(*copy_of)


def test_no_weights_at_all(copy_of):
    (copy_of[0] / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"has no model\*\.safetensors"):
        load_checkpoint(*copy_of)


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_corrupt_safetensors(copy_of, damage):
    path = copy_of[0] / "model.safetensors"
    blob = path.read_bytes()
    path.write_bytes(b"\x13\x00garbage" * 10 if damage == "garbage" else blob[: len(blob) // 2])
    with pytest.raises(CheckpointError, match=r"model\.safetensors is not a readable safetensors file"):
        load_checkpoint(*copy_of)


def test_index_naming_a_missing_shard(copy_of):
    index = {"weight_map": {"vlm.x": "model-00001-of-00002.safetensors"}}
    (copy_of[0] / "model.safetensors.index.json").write_text(json.dumps(index))
    with pytest.raises(CheckpointError, match=r"lists shards that are missing: model-00001-of-00002"):
        load_checkpoint(*copy_of)


def test_missing_tensors_are_named_and_counted(copy_of):
    tensors = weights(copy_of[0])
    dropped = sorted(k for k in tensors if k.startswith("vlm.model.language_model.layers.3."))
    for key in dropped:
        del tensors[key]
    rewrite(copy_of[0], tensors)
    with pytest.raises(CheckpointError) as error:
        load_checkpoint(*copy_of)
    message = str(error.value)
    assert f"{len(dropped)} missing tensors" in message and dropped[0] in message
    assert f"(+{len(dropped) - 5} more)" in message and "model.safetensors" in message


def test_unexpected_tensors_are_named(copy_of):
    tensors = weights(copy_of[0])
    tensors["transformer.extra.weight"] = torch.zeros(2)
    tensors["optimizer.step"] = torch.zeros(1)
    rewrite(copy_of[0], tensors)
    with pytest.raises(CheckpointError, match=r"2 unexpected tensors: optimizer\.step, transformer\.extra\.weight"
                                              r" \(1 outside the vlm\./transformer\./action_space\. prefixes\)"):
        load_checkpoint(*copy_of)


def test_misshaped_tensor_is_named_with_both_shapes(copy_of):
    tensors = weights(copy_of[0])
    key = "transformer.pos_emb"
    tensors[key] = torch.zeros(1, 10, tensors[key].shape[2])
    rewrite(copy_of[0], tensors)
    expected = r"transformer\.pos_emb \(1, 10, 64\) in model\.safetensors, model \(1, 208, 64\)"
    with pytest.raises(CheckpointError, match=expected):
        load_checkpoint(*copy_of)


def test_head_config_mismatch_reads_as_shape_errors(copy_of):
    edit_config(copy_of[0] / "config.json", depth=3)
    with pytest.raises(CheckpointError, match=r"missing tensors: transformer\.blocks\.2\."):
        load_checkpoint(*copy_of)


def test_vocabulary_mismatch(copy_of):
    tensors = weights(copy_of[0])
    key = "vlm.model.language_model.embed_tokens.weight"
    tensors[key] = tensors[key][:-1].clone()
    rewrite(copy_of[0], tensors)
    expected = r"vocabulary mismatch: .* has 293 rows .* plus the 12 CoT tokens needs 294 or 320"
    with pytest.raises(CheckpointError, match=expected):
        load_checkpoint(*copy_of)


def test_checkpoint_without_cot_keeps_the_base_vocabulary(copy_of):
    edit_config(copy_of[0] / "config.json", use_cot_training=False)
    with pytest.raises(CheckpointError, match=r"has 294 rows but the tokenizer of .* needs 282 or 320"):
        load_checkpoint(*copy_of)


def test_padded_vocabulary_rows_load_and_cot_tokens_keep_their_ids(copy_of):
    # 294 rows (tokenizer + CoT tokens) padded to the base's 320, as a checkpoint that kept Qwen's rows.
    tensors = weights(copy_of[0])
    key = "vlm.model.language_model.embed_tokens.weight"
    original = tensors[key]
    tensors[key] = torch.cat([original, torch.zeros(320 - original.shape[0], original.shape[1])])
    rewrite(copy_of[0], tensors)
    loaded = load_checkpoint(*copy_of)
    embedding = loaded.vlm.model.language_model.embed_tokens.weight
    assert embedding.shape[0] == 320 and loaded.vlm.lm_head.weight.shape[0] == 320
    ids = loaded.tokenizer.convert_tokens_to_ids(list(COT_TOKENS))
    assert ids == list(range(282, 294))
    assert torch.equal(embedding[:294], original)


def test_cot_checkpoint_without_the_cot_rows_is_refused(copy_of):
    # Rows for the base tokenizer only: the CoT tokens would index past the embedding.
    tensors = weights(copy_of[0])
    key = "vlm.model.language_model.embed_tokens.weight"
    tensors[key] = tensors[key][:282].clone()
    rewrite(copy_of[0], tensors)
    with pytest.raises(CheckpointError, match=r"has 282 rows .* plus the 12 CoT tokens needs 294 or 320"):
        load_checkpoint(*copy_of)


def test_invalid_head_or_action_config(copy_of):
    edit_config(copy_of[0] / "config.json", joint_norm_stats={"q01": [0.0] * 7})
    with pytest.raises(CheckpointError, match=r"config\.json: joint_norm_stats is missing \['q99'\]"):
        load_checkpoint(*copy_of)


def test_bad_device(tiny_checkpoint):
    with pytest.raises(CheckpointError, match="bad device 'gpu0'"):
        load_checkpoint(*tiny_checkpoint, reasoner_device="gpu0")


def test_saved_checkpoints_load_back_tensor_for_tensor(tiny_checkpoint, tmp_path):
    from gta_app.policy.checkpoint import save_checkpoint

    loaded = load_checkpoint(*tiny_checkpoint)
    saved = save_checkpoint(tmp_path / "ckpt-7", loaded.config, loaded.vlm, loaded.head, step=7)
    assert json.loads((saved / "state.json").read_text())["global_step"] == 7
    with safe_open(str(saved / "model.safetensors"), framework="pt") as handle:
        assert "vlm.lm_head.weight" not in handle.keys()  # tied to the embedding, as save_pretrained leaves it
    again = load_checkpoint(saved, tiny_checkpoint[1])
    for module in ("vlm", "head"):
        before, after = getattr(loaded, module).state_dict(), getattr(again, module).state_dict()
        assert before.keys() == after.keys()
        assert all(torch.equal(before[k], after[k]) for k in before)


def set_one_weight_in_place(path: Path, key: str, value: float) -> None:
    """Overwrite the first element of tensor `key` in the file, leaving its header byte-identical."""
    with path.open("r+b") as f:
        header_size = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(header_size))
        assert header[key]["dtype"] == "F32"
        f.seek(8 + header_size + header[key]["data_offsets"][0])
        f.write(struct.pack("<f", value))


def test_checkpoint_id_hashes_the_weights(copy_of, tiny_checkpoint):
    first = load_checkpoint(*tiny_checkpoint).checkpoint_id
    assert load_checkpoint(*copy_of).checkpoint_id == first  # the same weights elsewhere: the same id
    key, tensor = next((k, t) for k, t in sorted(weights(copy_of[0]).items()) if t.dtype == torch.float32)
    before = tensor.flatten()[0].item()
    set_one_weight_in_place(copy_of[0] / "model.safetensors", key, before + 0.5)
    assert weights(copy_of[0])[key].flatten()[0].item() == pytest.approx(before + 0.5)
    changed = load_checkpoint(*copy_of).checkpoint_id
    assert changed != first and changed.startswith("ckpt-0@")
    assert load_checkpoint(*copy_of).checkpoint_id == changed  # stable across loads
