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
- Samples that carry the simulator's truth of what stands where (`Encoded.regions`) add
  `patch_truth`'s dense term on the primary view's merged vision tokens, where the run
  trains a probe for it, and, where the CoT picks one of them (`Encoded.picked`), its
  grounding term on the decoder's attention (each a mean over the batch, weights
  `PATCH_LOSS_WEIGHT` and `GROUNDING_LOSS_WEIGHT`; neither is in the reference).
- Data without chains of thought (`use_cot_training` off) has no labelled token: the CoT
  term is zero and the head reads the prompt and image alone, as the reference trains then.
- Scheduled sampling (`decoded_share`, not in the reference): on that share of the action
  samples the head reads the reasoner's own greedy chain of thought (decoded without a
  gradient from the sample's prompt, then run teacher-forced), as it will at run time, while
  the CoT term still learns the true one. Which samples is drawn from each sample's seed.
- Each sample's noise and dropout come from its own seed, drawn from the batch's generator,
  so a data-parallel rank computing part of a global batch (`BatchShard`) gets exactly the
  terms one device gets for those samples.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from transformers import DynamicCache
from transformers.models.qwen3_vl.modeling_qwen3_vl import BaseModelOutputWithDeepstackFeatures

from gta_app.policy.checkpoint import LoadedCheckpoint
from gta_app.policy.cot import BOX_START, COT_END, COT_START
from gta_app.policy.prompt import build_prompt
from gta_app.policy.vision import GridInputs, Patches
from gta_app.training.data import Sample
from gta_app.training.patch_truth import (GROUNDING_LOSS_WEIGHT, PATCH_LOSS_WEIGHT, PatchTruth, Region,
                                         grounding_loss)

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
    regions: tuple[Region, ...] = ()  # the primary view's truth, where known (`patch_truth`)
    picked: int | None = None  # which of `regions` the CoT picks


@dataclass(frozen=True)
class TeacherForced:
    """What one teacher-forced pass gives."""

    logits: torch.Tensor  # [L, V]
    features: torch.Tensor | None  # [L, D], what the head reads; None for a CoT-only sample
    attentions: tuple[torch.Tensor, ...] | None  # per decoder layer [1, heads, L, L], where asked for


def encode(loaded: LoadedCheckpoint, sample: Sample, instruction: str) -> Encoded:
    """Tokenise prompt + CoT (labels from `<|cot_start|>` on) and preprocess both views."""
    primary = loaded.image_preprocessor(sample.primary)
    wrist = None if sample.wrist is None else loaded.image_preprocessor(sample.wrist)
    prompt = build_prompt(instruction, loaded.image_preprocessor.num_tokens(primary))
    ids = loaded.tokenizer(prompt + sample.cot_text, add_special_tokens=False)["input_ids"]
    start = ids.index(loaded.tokenizer.convert_tokens_to_ids(COT_START)) if sample.cot_text else len(ids)
    labels = [IGNORE] * start + ids[start:]
    return Encoded(torch.tensor([ids]), torch.tensor([labels]), primary, wrist,
                   torch.from_numpy(sample.proprio), torch.from_numpy(sample.action), sample.regions, sample.picked)


def labelled_tokens(encoded: Encoded) -> int:
    """The tokens the CoT cross-entropy is taken over (all but the first are predicted)."""
    return int((encoded.labels[0, 1:] != IGNORE).sum())


class Objective:
    """CoT cross-entropy plus flow matching, on one loaded checkpoint's modules."""

    def __init__(self, loaded: LoadedCheckpoint, cot_loss_weight: float = 1.0, truth: PatchTruth | None = None,
                 decoded_share: float = 0.0) -> None:
        self.vlm, self.head, self.space = loaded.vlm, loaded.head, loaded.action_space
        self.layers = loaded.feature_layers
        self.cot_loss_weight = cot_loss_weight
        self.truth = truth
        self.decoded_share = decoded_share
        if truth is not None:  # the grounding term reads attention weights, which only eager attention returns
            self.vlm.set_attn_implementation({"text_config": "eager"})
        self.box_start_id, self.cot_end_id = loaded.tokenizer.convert_tokens_to_ids([BOX_START, COT_END])
        self.cot_max_length = loaded.cot_max_length
        self.grid_inputs = GridInputs(self.vlm.model.visual)
        self.image_token_id = self.vlm.config.image_token_id
        self.device = next(self.head.parameters()).device

    def primary_features(self, patches: Patches) -> BaseModelOutputWithDeepstackFeatures:
        """The vision tower's output for the primary view, as the decoder takes it."""
        grid = patches.grid_thw
        return self.vlm.model.get_image_features(patches.pixel_values.to(self.device), grid, return_dict=True,
                                                 **self.grid_inputs(grid))

    def teacher_forced(self, encoded: Encoded, image: BaseModelOutputWithDeepstackFeatures | None = None,
                       attentions: bool = False) -> TeacherForced:
        """One teacher-forced sequence; `image`: its primary view's features, if already computed;
        `attentions`: with every decoder layer's attention weights (eager attention only)."""
        input_ids = encoded.input_ids.to(self.device)
        grid = encoded.primary.grid_thw
        image = image if image is not None else self.primary_features(encoded.primary)
        token_types = (input_ids == self.image_token_id).to(torch.int32)
        positions, _ = self.vlm.model.get_rope_index(input_ids, token_types, image_grid_thw=grid.to(self.device))
        acts = encoded.wrist is not None
        out = self.vlm(input_ids=input_ids, position_ids=positions, mm_encoder_outputs={"image": image},
                       output_hidden_states=acts, output_attentions=attentions, use_cache=False)
        features = torch.stack([out.hidden_states[i] for i in self.layers]).mean(dim=0)[0] if acts else None
        return TeacherForced(out.logits[0], features, out.attentions if attentions else None)

    @torch.no_grad()
    def decoded(self, encoded: Encoded, image: BaseModelOutputWithDeepstackFeatures) -> Encoded:
        """The sample as the head meets it at run time: its prompt and the reasoner's own greedy
        chain of thought up to `<|cot_end|>`, with no CoT labels and no truth."""
        start = int((encoded.labels[0] != IGNORE).nonzero()[0])  # <|cot_start|>, the prompt's last token
        prompt = encoded.input_ids[:, : start + 1].to(self.device)
        token_types = (prompt == self.image_token_id).to(torch.int32)
        positions, delta = self.vlm.model.get_rope_index(prompt, token_types,
                                                         image_grid_thw=encoded.primary.grid_thw.to(self.device))
        cache = DynamicCache(config=self.vlm.config.text_config)
        out = self.vlm(input_ids=prompt, position_ids=positions, mm_encoder_outputs={"image": image}, cache=cache,
                       use_cache=True, logits_to_keep=1)
        tokens: list[int] = []
        while len(tokens) < self.cot_max_length:
            tokens.append(int(out.logits[0, -1].argmax()))
            if tokens[-1] == self.cot_end_id:
                break
            at = torch.full((3, 1, 1), prompt.shape[1] + len(tokens) - 1 + int(delta[0, 0]), device=self.device)
            out = self.vlm(input_ids=torch.tensor([[tokens[-1]]], device=self.device), position_ids=at, cache=cache,
                           use_cache=True)
        ids = torch.cat([encoded.input_ids[:, : start + 1], torch.tensor([tokens])], dim=1)
        return replace(encoded, input_ids=ids, labels=torch.full_like(ids, IGNORE), regions=(), picked=None)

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
        patch_loss, grounding = torch.zeros((), device=self.device), torch.zeros((), device=self.device)
        for b, encoded in enumerate(batch, start=shard.offset):
            torch.manual_seed(seeds[b])  # this sample's dropout
            image = self.primary_features(encoded.primary)
            truth = self.truth
            forced = self.teacher_forced(encoded, image, attentions=truth is not None and encoded.picked is not None)
            logits, features = forced.logits, forced.features
            labels = encoded.labels[0, 1:].to(self.device)
            ce_sum = ce_sum + F.cross_entropy(logits[:-1], labels, ignore_index=IGNORE, reduction="sum")
            if truth is not None and encoded.regions:
                truth_loss = truth(image.pooler_output[0], encoded.regions, encoded.primary.grid_thw)
                patch_loss = patch_loss + PATCH_LOSS_WEIGHT * truth_loss / size
            if truth is not None and encoded.picked is not None and forced.attentions is not None:
                target = truth.cells(encoded.regions[encoded.picked], encoded.primary.grid_thw)
                looks = grounding_loss(forced.attentions, self._coordinate_positions(encoded),
                                       encoded.input_ids[0] == self.image_token_id, target)
                grounding = grounding + GROUNDING_LOSS_WEIGHT * looks / size
            if features is None:  # a CoT-only sample
                continue
            if self.decoded_share and labelled_tokens(encoded) and random.Random(seeds[b]).random() < self.decoded_share:
                features = self.teacher_forced(self.decoded(encoded, image), image).features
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
        if self.truth is None:
            return {"cot_loss": cot_loss, "action_loss": action_loss, "loss": cot_loss + action_loss}
        return {"cot_loss": cot_loss, "action_loss": action_loss, "patch_loss": patch_loss,
                "grounding_loss": grounding, "loss": cot_loss + action_loss + patch_loss + grounding}

    def _coordinate_positions(self, encoded: Encoded) -> torch.Tensor:
        """The positions whose logits write the CoT's coordinates: from its first box on (the
        pick's, in a layout sample's CoT of pick box and affordance point) to its end."""
        ids = encoded.input_ids[0]
        first_box = int((ids == self.box_start_id).nonzero()[0])
        return torch.arange(first_box, int((ids == self.cot_end_id).nonzero()[-1]))
