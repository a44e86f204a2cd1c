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


def reference_decode(reasoner: Reasoner, rgb: np.ndarray, prompt_text: str, limit: int):
    """The reference's loop: re-run the whole sequence for every token, no cache.

    Returns the generated ids (starting with <|cot_start|>) and the fed sequence.
    """
    prompt = reasoner.encode(rgb, prompt_text)
    vlm = reasoner.vlm
    ids = prompt.input_ids
    generated = [reasoner.cot_start_id]
    with torch.no_grad():
        for _ in range(limit - 1):
            out = vlm(
                input_ids=ids,
                pixel_values=prompt.patches.pixel_values,
                image_grid_thw=prompt.patches.grid_thw,
                mm_token_type_ids=(ids == vlm.config.image_token_id).int(),
            )
            token = int(out.logits[0, -1].argmax())
            generated.append(token)
            if token == reasoner.cot_end_id:
                break
            ids = torch.cat([ids, torch.tensor([[token]])], dim=1)
    return generated, ids


def full_pass_features(reasoner: Reasoner, rgb: np.ndarray, ids: torch.Tensor) -> torch.Tensor:
    patches = reasoner.preprocessor(rgb)
    vlm = reasoner.vlm
    with torch.no_grad():
        out = vlm(
            input_ids=ids,
            pixel_values=patches.pixel_values,
            image_grid_thw=patches.grid_thw,
            mm_token_type_ids=(ids == vlm.config.image_token_id).int(),
            output_hidden_states=True,
        )
    return torch.stack([out.hidden_states[i] for i in LAYERS]).mean(0)[0]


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
    expected, _ = reference_decode(reasoner, frame, prompt_text, reasoner.cot_max_length)
    assert list(thought.token_ids) == expected
    assert len(set(expected[1:])) > 3  # the tiny model really decodes, not one repeated token


def test_features_equal_one_full_pass_over_the_fed_sequence(reasoner, frame, prompt_text):
    thought = reasoner.think(frame, prompt_text)
    prompt = reasoner.encode(frame, prompt_text)
    fed = torch.cat([prompt.input_ids, torch.tensor([list(thought.token_ids[1:-1])])], dim=1)
    expected = full_pass_features(reasoner, frame, fed)
    assert thought.features.shape == expected.shape == (fed.shape[1], 64)
    torch.testing.assert_close(thought.features, expected, rtol=1e-4, atol=1e-4)
    assert thought.timings["tokens"] == len(thought.token_ids)
    assert thought.timings["prompt_tokens"] == prompt.input_ids.shape[1]


def test_decoding_stops_at_cot_end(loaded, reasoner, frame, prompt_text):
    free = reasoner.think(frame, prompt_text).token_ids
    assert not any(t == reasoner.cot_end_id for t in free)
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


def test_without_cot_only_the_prompt_is_encoded(loaded, frame, prompt_text):
    plain = Reasoner(loaded.vlm, loaded.tokenizer, loaded.image_preprocessor, use_cot=False, layers=LAYERS)
    thought = plain.think(frame, prompt_text)
    ids = plain.encode(frame, prompt_text).input_ids
    assert thought.token_ids == () and thought.timings["tokens"] == 0
    torch.testing.assert_close(thought.features, full_pass_features(plain, frame, ids), rtol=1e-4, atol=1e-4)
