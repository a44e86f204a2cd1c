"""The dense what-stands-where target for the vision tower: each merged token's cell, the share of
it each kind of object's box covers, in the tokens' own row-major order."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from gta_app.training.patch_truth import PatchTruth, coverage, grounding_loss


def test_a_box_covers_the_cells_it_lies_over_in_token_order() -> None:
    # An 8x4 grid (rows x cols) of cells 125 wide and 250 high in model coordinates.
    target = coverage([(1, (875, 0, 1000, 250)), (0, (0, 500, 62.5, 625))], rows=4, cols=8, kinds=2)
    assert target.shape == (32, 2)
    assert target[7, 1] == 1.0 and target[:, 1].sum() == 1.0  # the top-right cell, wholly
    assert target[16, 0] == pytest.approx(0.25)  # row 2, column 0: half its width, half its height
    assert target[:, 0].sum() == pytest.approx(0.25)


def test_boxes_of_one_kind_take_the_larger_share_and_a_kind_outside_is_refused() -> None:
    overlapping = [(0, (0, 0, 125, 250)), (0, (0, 0, 62.5, 250))]
    assert coverage(overlapping, rows=4, cols=8, kinds=1)[0, 0] == 1.0
    with pytest.raises(ValueError, match="kind 3 is outside the probe's 2 kinds"):
        coverage([(3, (0, 0, 10, 10))], rows=2, cols=2, kinds=2)


def test_the_probe_is_the_cross_entropy_of_its_predictions_and_trains_the_tokens() -> None:
    torch.manual_seed(0)
    truth = PatchTruth(width=6, kinds=2, merge=2)
    tokens = torch.randn(8, 6, requires_grad=True)  # a 4x8 patch grid: 2x4 merged tokens
    regions = [(0, (0, 0, 250, 500))]
    loss = truth(tokens, regions, torch.tensor([[1, 4, 8]]))
    normalised = tokens / tokens.pow(2).mean(dim=-1, keepdim=True).sqrt()  # what the decoder's first norm sees
    expected = F.binary_cross_entropy_with_logits(truth.probe(normalised), coverage(regions, 2, 4, 2))
    assert torch.allclose(loss, expected, atol=1e-6)
    loss.backward()
    assert tokens.grad is not None and tokens.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="7 vision tokens for a 2x4 merged grid"):
        truth(tokens[:7], regions, torch.tensor([[1, 4, 8]]))


def test_the_grounding_term_is_the_share_of_the_heads_image_attention_on_the_picked_cells() -> None:
    # Two layers, 2 heads, a sequence of 4 image tokens then 3 text tokens.
    image = torch.tensor([True] * 4 + [False] * 3)
    target = torch.tensor([False, True, True, False])
    first = torch.rand(1, 2, 7, 7)  # the first layer is not taught
    second = torch.zeros(1, 2, 7, 7)
    second[0, 0, 5, :4] = torch.tensor([0.1, 0.2, 0.2, 0.1])  # 2/3 of its image share on the target
    second[0, 0, 5, 4:] = 0.4  # attention on the text is left free
    second[0, 0, 6, :4] = torch.tensor([0.0, 0.5, 0.5, 0.0])  # all of it
    second[0, 1] = 1 / 7  # other heads are left free
    loss = grounding_loss((first, second), torch.tensor([5, 6]), image, target)
    assert loss == pytest.approx(-(math.log(2 / 3) + math.log(1.0)) / 2)
    with pytest.raises(ValueError, match="covers no cell"):
        grounding_loss((first, second), torch.tensor([5]), image, torch.zeros(4, dtype=torch.bool))


def test_the_picked_cells_are_those_its_box_overlaps() -> None:
    truth = PatchTruth(width=4, kinds=1, merge=2)
    cells = truth.cells((0, (130, 0, 260, 240)), torch.tensor([[1, 4, 8]]))  # 2x4 cells of 250 x 500
    assert cells.tolist() == [True, True, False, False, False, False, False, False]
