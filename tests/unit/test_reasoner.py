"""The cached reasoner against the reference's plain loop, on the tiny Qwen3-VL."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gta_app.policy.checkpoint import load_checkpoint
from gta_app.policy.prompt import build_prompt
from gta_app.policy.reasoner import Reasoner

torch.set_num_threads(1)

LAYERS = (-4, -3, -2, -1)


@pytest.fixture(scope="module")
def loaded(tiny_checkpoint):
    return load_checkpoint(*tiny_checkpoint)


@pytest.fixture(scope="module")
def reasoner(loaded):
    return Reasoner(loaded.vlm, loaded.tokenizer, loaded.image_preprocessor,
                    use_cot=True, cot_max_length=loaded.cot_max_length, layers=LAYERS)


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    return np.random.default_rng(7).integers(0, 256, (480, 640, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def prompt_text() -> str:
    return build_prompt("pick up the red cube and put it in the bowl", 64)


def reference_pass(reasoner: Reasoner, rgb: np.ndarray, prompt_text: str, continuation: list[int]):
    """One uncached forward over prompt + `continuation`, built as the reference does.

    Image features are scattered into the prompt's embeddings (`masked_scatter`), the
    prompt's M-RoPE positions come from `get_rope_index`, and each later token takes the
    previous position + 1 on all three axes. Returns (last-token logits, features).
    """
    vlm = reasoner.vlm
    prompt = reasoner.encode(rgb, prompt_text)
    ids, grid = prompt.input_ids, prompt.patches.grid_thw
    with torch.no_grad():
        image = vlm.model.get_image_features(prompt.patches.pixel_values, grid, return_dict=True)
        image_mask = ids == vlm.config.image_token_id
        positions, _ = vlm.model.get_rope_index(ids, image_mask.int(), image_grid_thw=grid)
        embed = vlm.model.language_model.embed_tokens
        embeds = embed(ids).masked_scatter(image_mask[..., None], torch.cat(image.pooler_output))
        if continuation:
            n = len(continuation)
            embeds = torch.cat([embeds, embed(torch.tensor([continuation]))], dim=1)
            positions = torch.cat([positions, positions[:, :, -1:] + torch.arange(1, n + 1)], dim=2)
            image_mask = torch.nn.functional.pad(image_mask, (0, n), value=False)
        out = vlm.model.language_model(
            inputs_embeds=embeds, position_ids=positions, visual_pos_masks=image_mask,
            deepstack_visual_embeds=[torch.cat(f) for f in image.deepstack_features],
            output_hidden_states=True,
        )
        logits = vlm.lm_head(out.last_hidden_state[0, -1])
    return logits, torch.stack([out.hidden_states[i] for i in LAYERS]).mean(0)[0]


def reference_decode(reasoner: Reasoner, rgb: np.ndarray, prompt_text: str, limit: int) -> list[int]:
    """The reference's loop (`_generate_actions_with_cot`): the whole sequence again per token."""
    generated = [reasoner.cot_start_id]
    for _ in range(limit - 1):
        logits, _ = reference_pass(reasoner, rgb, prompt_text, generated[1:])
        generated.append(int(logits.argmax()))
        if generated[-1] == reasoner.cot_end_id:
            break
    return generated


@pytest.mark.parametrize("shape", [(480, 640), (720, 1280), (256, 256), (300, 200)])
def test_any_frame_becomes_64_image_tokens(reasoner, shape):
    rgb = np.zeros((*shape, 3), np.uint8)
    patches = reasoner.preprocessor(rgb)
    assert patches.grid_thw.tolist() == [[1, 16, 16]]
    assert tuple(patches.pixel_values.shape) == (256, 3 * 2 * 16 * 16)
    assert reasoner.preprocessor.num_tokens(patches) == 64


def test_preprocessing_uses_lanczos_and_unit_normalisation(reasoner):
    rgb = np.full((480, 640, 3), 255, np.uint8)
    rgb[:, :, 1] = 0
    values = reasoner.preprocessor(rgb).pixel_values.view(256, 3, 2, 16, 16)
    assert torch.allclose(values[:, 0], torch.tensor(1.0)) and torch.allclose(values[:, 1], torch.tensor(-1.0))


def test_prompt_with_the_wrong_image_token_count_is_refused(reasoner, frame):
    with pytest.raises(ValueError, match="prompt holds 63 image tokens but the image needs 64"):
        reasoner.encode(frame, build_prompt("pick", 63))


def test_cached_decode_matches_the_reference_loop(reasoner, frame, prompt_text):
    thought = reasoner.think(frame, prompt_text)
    expected = reference_decode(reasoner, frame, prompt_text, reasoner.cot_max_length)
    assert list(thought.token_ids) == expected
    assert len(set(expected[1:])) > 3  # the tiny model really decodes, not one repeated token


def test_features_equal_one_full_pass_over_the_fed_sequence(reasoner, frame, prompt_text):
    thought = reasoner.think(frame, prompt_text)
    prompt = reasoner.encode(frame, prompt_text)
    _, expected = reference_pass(reasoner, frame, prompt_text, list(thought.token_ids[1:-1]))
    fed = prompt.input_ids.shape[1] + len(thought.token_ids) - 2
    assert thought.features.shape == expected.shape == (fed, 64)
    torch.testing.assert_close(thought.features, expected, rtol=1e-4, atol=1e-4)
    assert thought.timings["tokens"] == len(thought.token_ids)
    assert thought.timings["prompt_tokens"] == prompt.input_ids.shape[1]


def test_decoding_stops_at_cot_end(loaded, reasoner, frame, prompt_text):
    free = reasoner.think(frame, prompt_text, decode_tokens=loaded.cot_max_length - 1).token_ids
    stopping = Reasoner(loaded.vlm, loaded.tokenizer, loaded.image_preprocessor,
                        cot_max_length=loaded.cot_max_length, layers=LAYERS)
    stopping.cot_end_id = free[5]  # pretend the 6th id is <|cot_end|>
    first = free.index(free[5], 1)
    thought = stopping.think(frame, prompt_text)
    assert thought.finished and thought.token_ids == free[: first + 1]
    # Fed: the prompt (ending in <|cot_start|>) and every generated id but the last.
    assert thought.features.shape[0] == reasoner.encode(frame, prompt_text).input_ids.shape[1] + first - 1


def test_forced_length_and_budget(reasoner, frame, prompt_text):
    forced = reasoner.think(frame, prompt_text, decode_tokens=40, feature_budget=30)
    assert len(forced.token_ids) == 41 and not forced.finished
    assert forced.features.shape == (30, 64)


@pytest.mark.parametrize("compiled", [False, True])
def test_static_cache_and_compiled_step_decode_the_same(loaded, reasoner, frame, prompt_text, compiled):
    expected = reasoner.think(frame, prompt_text, decode_tokens=12)
    static = Reasoner(loaded.vlm, loaded.tokenizer, loaded.image_preprocessor, layers=LAYERS, static_cache=True)
    if compiled:
        static.compile_decode(mode="default", backend="eager")  # the CPU stand-in for CUDA graphs
    thought = static.think(frame, prompt_text, decode_tokens=12)
    assert thought.token_ids == expected.token_ids
    torch.testing.assert_close(thought.features, expected.features, rtol=1e-4, atol=1e-4)
    cache = static._static
    again = static.think(frame, prompt_text, decode_tokens=12)  # the one cache, reset, not reallocated
    assert static._static is cache and again.token_ids == expected.token_ids


def test_multi_token_verification_pass_and_rollback(reasoner, frame, prompt_text):
    drafts = list(reasoner.think(frame, prompt_text).token_ids[1:6])
    prompt = reasoner.encode(frame, prompt_text)
    decoding, _ = reasoner.prefill(prompt)
    singles = [reasoner.forward_tokens(torch.tensor([[t]]), decoding) for t in drafts]
    reasoner.rollback(decoding, len(drafts))
    assert decoding.cache.get_seq_length() == prompt.input_ids.shape[1]
    verify = reasoner.forward_tokens(torch.tensor([drafts]), decoding)
    torch.testing.assert_close(verify.logits, torch.cat([s.logits for s in singles]), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(verify.features, torch.cat([s.features for s in singles]), rtol=1e-4, atol=1e-4)
    # Greedy verification accepts exactly the tokens the model would have produced.
    assert verify.logits[:-1].argmax(-1).tolist() == drafts[1:]


def test_a_static_cache_rolls_back_outside_inference_mode(loaded, frame, prompt_text):
    static = Reasoner(loaded.vlm, loaded.tokenizer, loaded.image_preprocessor, layers=LAYERS, static_cache=True)
    prompt = static.encode(frame, prompt_text)
    decoding, _ = static.prefill(prompt)
    static.forward_tokens(torch.tensor([[5, 6, 7]]), decoding)
    static.rollback(decoding, 3)  # its length is an inference tensor, updated in place
    assert int(decoding.cache.get_seq_length()) == prompt.input_ids.shape[1]


def test_without_cot_only_the_prompt_is_encoded(loaded, frame, prompt_text):
    plain = Reasoner(loaded.vlm, loaded.tokenizer, loaded.image_preprocessor, use_cot=False, layers=LAYERS)
    thought = plain.think(frame, prompt_text)
    assert thought.token_ids == () and thought.timings["tokens"] == 0
    _, expected = reference_pass(plain, frame, prompt_text, [])
    assert expected.shape[0] == plain.encode(frame, prompt_text).input_ids.shape[1]
    torch.testing.assert_close(thought.features, expected, rtol=1e-4, atol=1e-4)
