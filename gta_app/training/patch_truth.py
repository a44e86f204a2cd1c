"""What stands where, per vision token: a dense target for the vision tower from the simulator's truth.

Trained on chains of thought alone, the reasoner learns the answer most layouts share before
it reads the image, and the tower's merged tokens end up carrying their position and little
of what stands there: after 4,500 steps of layout pretraining a token differed between
layouts by 2 % of its norm (0.5 % after the decoder's first norm), and the CoT loss with
another layout's image equalled the loss with its own to five digits. A linear probe on
every merged token, predicting how much of the token's cell each kind of object covers,
keeps what stands where in the tokens the decoder reads. It reads each token divided by its
root mean square, as the decoder's first norm does, so what it needs must stand out against
the part every token shares (with the probe on raw tokens that part had grown to 99 % of
a token's norm by step 500).

Tokens that say what stands where are not yet read: the decoder can still write its
coordinates from the prompt alone. So one head of every decoder layer after the first
(`GROUNDING_HEAD`) is taught where to look: of the attention that head gives the image from
each position writing the CoT's coordinates, the share on the picked object's cells is
raised (`grounding_loss`, its negative log). The rest of the model stays free.

The probe trains with the run (its weights are in the training state, so a resumed run
continues it) and is not part of the checkpoint: the policy never runs it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from gta_core.messages import ModelBox

MODEL_SPAN = 1000  # model coordinates run 0 .. 1000 across the image, both axes
PATCH_LOSS_WEIGHT = 1.0
GROUNDING_LOSS_WEIGHT = 0.1  # the term starts near log(64 tokens / 2 covered) = 3.5
GROUNDING_HEAD = 0

Region = tuple[int, ModelBox]  # (kind of object, its box in model coordinates)


def coverage(regions: Sequence[Region], rows: int, cols: int, kinds: int) -> torch.Tensor:
    """[rows * cols, kinds], row-major like the merged tokens: the share of each cell that a
    box of each kind covers (boxes of one kind overlapping a cell: the larger share)."""
    edges_x = torch.linspace(0, MODEL_SPAN, cols + 1, dtype=torch.float64)
    edges_y = torch.linspace(0, MODEL_SPAN, rows + 1, dtype=torch.float64)
    cell_area = (MODEL_SPAN / cols) * (MODEL_SPAN / rows)
    out = torch.zeros(rows, cols, kinds, dtype=torch.float64)
    for kind, (x1, y1, x2, y2) in regions:
        if not 0 <= kind < kinds:
            raise ValueError(f"region kind {kind} is outside the probe's {kinds} kinds")
        width = (torch.clamp(edges_x[1:], max=x2) - torch.clamp(edges_x[:-1], min=x1)).clamp(min=0)
        height = (torch.clamp(edges_y[1:], max=y2) - torch.clamp(edges_y[:-1], min=y1)).clamp(min=0)
        out[..., kind] = torch.maximum(out[..., kind], height[:, None] * width[None, :] / cell_area)
    return out.reshape(rows * cols, kinds).to(torch.float32)


class PatchTruth(torch.nn.Module):
    """A linear probe from merged vision tokens (RMS-normalised) to each kind's cover of the token's cell."""

    def __init__(self, width: int, kinds: int, merge: int) -> None:
        super().__init__()
        self.kinds, self.merge = kinds, merge
        self.probe = torch.nn.Linear(width, kinds)

    def grid(self, grid_thw: torch.Tensor) -> tuple[int, int]:
        """(rows, cols) of the merged tokens of a view's patch grid [1, 3]."""
        _, grid_h, grid_w = (int(v) for v in grid_thw[0])
        return grid_h // self.merge, grid_w // self.merge

    def cells(self, region: Region, grid_thw: torch.Tensor) -> torch.Tensor:
        """[rows * cols] bool: the merged tokens whose cells `region`'s box overlaps."""
        return coverage([(0, region[1])], *self.grid(grid_thw), kinds=1)[:, 0] > 0

    def forward(self, tokens: torch.Tensor, regions: Sequence[Region], grid_thw: torch.Tensor) -> torch.Tensor:
        """Binary cross-entropy of the probe on one view's merged tokens [rows * cols, width]."""
        rows, cols = self.grid(grid_thw)
        if tokens.shape[0] != rows * cols:
            raise ValueError(f"{tokens.shape[0]} vision tokens for a {rows}x{cols} merged grid")
        target = coverage(regions, rows, cols, self.kinds).to(tokens.device)
        return F.binary_cross_entropy_with_logits(self.probe(F.rms_norm(tokens.float(), (tokens.shape[-1],))), target)


def grounding_loss(attentions: Sequence[torch.Tensor], queries: torch.Tensor, image: torch.Tensor,
                   target: torch.Tensor) -> torch.Tensor:
    """Mean over the decoder layers after the first and over `queries` (positions) of
    -log(the share of head GROUNDING_HEAD's attention on the image that falls on `target`).

    attentions: per layer [1, heads, L, L]; image: [L] bool, the image tokens' positions, in
    token order; target: [image tokens] bool, the picked object's cells."""
    if not target.any():
        raise ValueError("the picked object covers no cell of the image")
    target = target.to(attentions[0].device)
    losses = []
    for layer in attentions[1:]:
        on_image = layer[0, GROUNDING_HEAD][queries][:, image.to(layer.device)]  # [queries, image tokens]
        share = on_image[:, target].sum(-1) / on_image.sum(-1)
        losses.append(-share.clamp_min(1e-12).log().mean())
    return torch.stack(losses).mean()
