"""The reference's training objective (`models/modeling_xvla.py` `forward`, `models/action_hub.py`).

- CoT cross-entropy: the prompt and the sample's CoT are one sequence; labels are -100
  before `<|cot_start|>` (so `<|cot_start|>` itself and every CoT token up to
  `<|cot_end|>` are predicted), logits[:-1] against labels[1:], mean over the batch's
  labelled tokens, times `cot_loss_weight` (1.0).
- Flow matching: t = (u + b / B) mod (1 - 1e-5), one u per batch; x_t = t * noise +
  (1 - t) * action; the head, given x_t (and proprio, zeroed in the action space's
  zeroed channels), predicts the clean action; loss = MSE(prediction, action) * 500
  (`JointActionSpace.ACTION_SCALE`).
- The head reads the mean of the selected decoder layers over the whole sequence
  (prompt, image and CoT; truncated to its token budget) and the wrist view's merged
  vision-tower tokens, as on the reference's CoT training path.
- A CoT-only sample (the layout pretraining, `training.layouts`) has no wrist view and
  no action: it adds its CoT term and nothing to the flow-matching term, as the
  reference's `cot_only_pretrain` stage trains the reasoner alone.
- Data without chains of thought (`use_cot_training` off) has no labelled token: the CoT
  term is zero and the head reads the prompt and image alone, as the reference trains then.
- Each sample's noise and dropout come from its own seed, drawn from the batch's generator,
  so a data-parallel rank computing part of a global batch (`BatchShard`) gets exactly the
  terms one device gets for those samples.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from gta_app.policy.checkpoint import LoadedCheckpoint
from gta_app.policy.cot import COT_START
from gta_app.policy.prompt import build_prompt
from gta_app.policy.vision import GridInputs, Patches
from gta_app.training.data import Sample

IGNORE = -100
ACTION_LOSS_SCALE = 500.0  # the joint action space's ACTION_SCALE
T_MAX = 1 - 1e-5


@dataclass(frozen=True)
class BatchShard:
    """The samples one data-parallel rank computes: the global index of its first, and the
    global batch's size and labelled CoT tokens, by which its terms are normalised."""

    offset: int
    size: int
    labelled: int


@dataclass(frozen=True)
class Encoded:
    """One sample as the model takes it."""

    input_ids: torch.Tensor  # [1, L]
    labels: torch.Tensor  # [1, L], IGNORE outside the CoT
    primary: Patches
    wrist: Patches | None  # None: a CoT-only sample (no action term)
    proprio: torch.Tensor  # [dim_action]
    action: torch.Tensor  # [num_actions, dim_action]


def encode(loaded: LoadedCheckpoint, sample: Sample, instruction: str) -> Encoded:
    """Tokenise prompt + CoT (labels from `<|cot_start|>` on) and preprocess both views."""
    primary = loaded.image_preprocessor(sample.primary)
    wrist = None if sample.wrist is None else loaded.image_preprocessor(sample.wrist)
    prompt = build_prompt(instruction, loaded.image_preprocessor.num_tokens(primary))
    ids = loaded.tokenizer(prompt + sample.cot_text, add_special_tokens=False)["input_ids"]
    start = ids.index(loaded.tokenizer.convert_tokens_to_ids(COT_START)) if sample.cot_text else len(ids)
    labels = [IGNORE] * start + ids[start:]
    return Encoded(torch.tensor([ids]), torch.tensor([labels]), primary, wrist,
                   torch.from_numpy(sample.proprio), torch.from_numpy(sample.action))


def labelled_tokens(encoded: Encoded) -> int:
    """The tokens the CoT cross-entropy is taken over (all but the first are predicted)."""
    return int((encoded.labels[0, 1:] != IGNORE).sum())


class Objective:
    """CoT cross-entropy plus flow matching, on one loaded checkpoint's modules."""

    def __init__(self, loaded: LoadedCheckpoint, cot_loss_weight: float = 1.0) -> None:
        self.vlm, self.head, self.space = loaded.vlm, loaded.head, loaded.action_space
        self.layers = loaded.feature_layers
        self.cot_loss_weight = cot_loss_weight
        self.grid_inputs = GridInputs(self.vlm.model.visual)
        self.image_token_id = self.vlm.config.image_token_id
        self.device = next(self.head.parameters()).device

    def teacher_forced(self, encoded: Encoded) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(logits [L, V], head features [L, D]; None for a CoT-only sample) of one
        teacher-forced sequence."""
        input_ids = encoded.input_ids.to(self.device)
        grid = encoded.primary.grid_thw
        image = self.vlm.model.get_image_features(encoded.primary.pixel_values.to(self.device), grid,
                                                  return_dict=True, **self.grid_inputs(grid))
        token_types = (input_ids == self.image_token_id).to(torch.int32)
        positions, _ = self.vlm.model.get_rope_index(input_ids, token_types, image_grid_thw=grid.to(self.device))
        acts = encoded.wrist is not None
        out = self.vlm(input_ids=input_ids, position_ids=positions, mm_encoder_outputs={"image": image},
                       output_hidden_states=acts, use_cache=False)
        if not acts:
            return out.logits[0], None
        features = torch.stack([out.hidden_states[i] for i in self.layers]).mean(dim=0)[0]
        return out.logits[0], features

    def _wrist(self, patches: Patches) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The wrist view's tokens, zeros for views no camera gives, and the mask hiding them."""
        grid = patches.grid_thw
        tokens = self.vlm.model.visual(patches.pixel_values.to(self.device), grid_thw=grid,
                                       **self.grid_inputs(grid)).pooler_output
        missing = self.head.config.aux_views - 1
        if missing <= 0:
            return tokens[: tokens.shape[0] * self.head.config.aux_views], None
        mask = torch.zeros(1, tokens.shape[0] * (missing + 1), dtype=torch.bool, device=self.device)
        mask[:, : tokens.shape[0]] = True
        return torch.cat([tokens, tokens.new_zeros(missing * tokens.shape[0], tokens.shape[1])]), mask

    def __call__(self, batch: Sequence[Encoded], generator: torch.Generator,
                 shard: BatchShard | None = None) -> dict[str, torch.Tensor]:
        """{"cot_loss", "action_loss", "loss"} of a batch, or of `shard`'s share of a global
        batch (its terms normalised by the global batch); t and the samples' seeds come from
        `generator`."""
        shard = shard or BatchShard(0, len(batch), sum(map(labelled_tokens, batch)))
        size = shard.size
        t = (torch.rand(1, generator=generator) + torch.arange(size) / size) % T_MAX
        seeds = torch.randint(2**62, (size,), generator=generator).tolist()
        zeroed = list(self.space.zeroed_channels)
        ce_sum, action_loss = torch.zeros((), device=self.device), torch.zeros((), device=self.device)
        for b, encoded in enumerate(batch, start=shard.offset):
            torch.manual_seed(seeds[b])  # this sample's dropout
            logits, features = self.teacher_forced(encoded)
            labels = encoded.labels[0, 1:].to(self.device)
            ce_sum = ce_sum + F.cross_entropy(logits[:-1], labels, ignore_index=IGNORE, reduction="sum")
            if features is None:  # a CoT-only sample
                continue
            action = encoded.action.to(self.device)[None]
            noise = torch.randn(action.shape, generator=torch.Generator().manual_seed(seeds[b])).to(self.device)
            tb = t[b : b + 1].to(self.device)
            noisy = noise * tb.view(-1, 1, 1) + action * (1 - tb).view(-1, 1, 1)
            proprio = encoded.proprio.to(self.device)[None].clone()
            noisy[..., zeroed], proprio[..., zeroed] = 0.0, 0.0
            aux, aux_mask = self._wrist(encoded.wrist)
            predicted = self.head(features[None], aux[None], noisy, proprio, tb, aux_token_mask=aux_mask)
            action_loss = action_loss + F.mse_loss(predicted, action) * ACTION_LOSS_SCALE / size
        cot_loss = self.cot_loss_weight * ce_sum / max(shard.labelled, 1)
        return {"cot_loss": cot_loss, "action_loss": action_loss, "loss": cot_loss + action_loss}
