"""gta-app against the public GTA-VLA reference code, number for number.

The expected values in tests/golden/reference.json were produced by the reference code
itself (`scripts/reference_goldens.py`); the cases are in `reference_cases.py`. Strings and
token ids must be equal; tensors agree to float32 round-off (the reference re-runs the
whole sequence per token where gta-app keeps a KV cache).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gta_app.policy.checkpoint import check_keys
from gta_app.policy.tiny import tiny_vlm_config
from gta_app.policy.vision import ImageGeometry, ImagePreprocessor
from reference_cases import (
    GOLDEN_PATH, MODEL_CASES, app_answer, app_instruction, frame, guidance_cases, load_golden, write_case,
)

torch.set_num_threads(1)
GOLDEN = load_golden()
FEATURE_ATOL = 1e-4  # projected features (values of order 1)
ACTION_ATOL = 1e-5  # rad, m, or ee6d units


@pytest.mark.parametrize("name", sorted(guidance_cases()))
def test_guidance_strings_equal_the_reference_augmenters(name):
    golden = GOLDEN["guidance"][name]
    assert golden["case"] == guidance_cases()[name]
    assert app_instruction(golden["case"]) == golden["instruction"]


def test_every_model_case_has_reference_numbers():
    assert sorted(GOLDEN["models"]) == sorted(MODEL_CASES)


@pytest.mark.parametrize("name", sorted(MODEL_CASES))
def test_model_case_equals_the_reference(name, tmp_path):
    golden = GOLDEN["models"][name]
    app = app_answer(*write_case(tmp_path, name), name)
    assert app.instruction == golden["instruction"]
    assert app.prompt_ids == golden["prompt_ids"]
    assert app.cot_text == golden["cot_text"]
    assert app.features.shape[0] == golden["feature_tokens"]
    np.testing.assert_allclose(app.features, golden["features_projected"], rtol=0, atol=FEATURE_ATOL)
    np.testing.assert_allclose(app.proprio, golden["proprio"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(app.actions, golden["actions"], rtol=0, atol=ACTION_ATOL)


@pytest.mark.parametrize("name", sorted(MODEL_CASES))
def test_checkpoints_gta_app_writes_load_whole_in_the_reference(name):
    golden = GOLDEN["models"][name]
    assert golden["mismatched_tensors"] == []
    assert golden["loaded_tensors"] == golden["expected_tensors"]
    assert golden["app_max_action_diff"] < ACTION_ATOL


def test_what_the_head_reads_per_configuration():
    """Views as the reference feeds them: zeros for a third view, masked only without CoT."""
    models = GOLDEN["models"]
    assert (models["three_views"]["aux_tokens"], models["three_views"]["aux_masked_tokens"]) == (128, 64)
    assert (models["three_views_cot"]["aux_tokens"], models["three_views_cot"]["aux_masked_tokens"]) == (128, 0)
    assert (models["dual_frequency"]["main_tokens"], models["dual_frequency"]["aux_tokens"]) == (64, 64)
    assert (models["dual_frequency_cot"]["main_tokens"], models["dual_frequency_cot"]["aux_tokens"]) == (0, 0)
    assert models["unresized_cot"]["aux_tokens"] == 300
    assert models["one_view_cot"]["aux_tokens"] == 0


def test_a_checkpoint_the_reference_writes_loads_in_gta_app():
    from transformers import Qwen3VLForConditionalGeneration

    from gta_app.policy.action_head import HeadConfig, SoftPromptedTransformer

    golden = GOLDEN["reference_checkpoint"]
    vlm_config = tiny_vlm_config()
    vlm_config.text_config.vocab_size = golden["tensor_shapes"]["vlm.model.language_model.embed_tokens.weight"][0]
    with torch.device("meta"):
        vlm = Qwen3VLForConditionalGeneration(vlm_config)
        head = SoftPromptedTransformer(HeadConfig.from_config(golden["config"], vlm_dim=64, vision_dim=64))
    targets = {f"vlm.{k}": v for k, v in vlm.state_dict().items()}
    targets |= {f"transformer.{k}": v for k, v in head.state_dict().items()}
    shapes = {k: (0, tuple(v)) for k, v in golden["tensor_shapes"].items()}
    check_keys(targets, shapes, [GOLDEN_PATH], optional={"vlm.lm_head.weight"})
    assert golden["app_max_action_diff"] < ACTION_ATOL and golden["app_cot_equal"]


@pytest.mark.parametrize(("label", "geometry"), [("unresized", ImageGeometry()),
                                                 ("resize_short_side_256", ImageGeometry((256, 256)))])
def test_views_equal_the_training_pipelines_for_the_exported_geometry(label, geometry, tiny_checkpoint):
    golden = GOLDEN["data_pipeline"][label]
    patches = ImagePreprocessor.from_base_model(tiny_checkpoint[1], geometry)(frame("primary").rgb)
    assert patches.grid_thw[0].tolist() == golden["grid_thw"]
    assert float(patches.pixel_values.double().sum()) == pytest.approx(golden["pixel_sum"], rel=1e-6)
    assert float(patches.pixel_values.double().abs().sum()) == pytest.approx(golden["pixel_abs_sum"], rel=1e-6)
