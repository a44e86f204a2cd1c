"""Camera image -> Qwen3-VL patches, and the vision tower features the action head reads.

A frame is sized as the checkpoint was trained (`ImageGeometry`), then goes through the
Qwen2-VL image processor (patch 16, temporal patch 2, merge 2, mean/std 0.5). The
reference's inference server feeds frames unresized (640x480 becomes a 30x40 patch grid,
300 tokens after the 2x2 merge); its training pipeline resizes to a square only when the
dataset meta sets `resize_short_side` (bilinear); its Gradio demo resizes to 256x256
(LANCZOS). The PIL image processor is used because the torchvision-backed one (what
`AutoProcessor` builds) is not a dependency.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil, smart_resize

RESIZE_KEY = "resize_short_side"  # the data pipeline's meta key, also read from a checkpoint's config.json
FILTERS: dict[str, Image.Resampling] = {
    "bilinear": Image.Resampling.BILINEAR,  # the training pipeline's
    "lanczos": Image.Resampling.LANCZOS,  # the Gradio demo's
    "bicubic": Image.Resampling.BICUBIC,
    "nearest": Image.Resampling.NEAREST,
}


@dataclass(frozen=True, slots=True)
class ImageGeometry:
    """How every view is sized before the image processor, and where that came from."""

    size: tuple[int, int] | None = None  # (width, height); None: as captured
    filter: str = "bilinear"
    source: str = "reference inference (unresized)"

    def __post_init__(self) -> None:
        if self.size is not None and (len(self.size) != 2 or min(self.size) <= 0):
            raise ValueError(f"image size must be two positive integers (width, height), got {self.size}")
        if self.filter not in FILTERS:
            raise ValueError(f"image filter must be one of {', '.join(FILTERS)}, got {self.filter!r}")

    def apply(self, image: Image.Image) -> Image.Image:
        if self.size is None or image.size == self.size:
            return image
        return image.resize(self.size, FILTERS[self.filter])

    def fed_size(self, width: int, height: int) -> tuple[int, int]:
        """(width, height) of a `width` x `height` frame after this geometry."""
        return self.size if self.size is not None else (width, height)

    def as_metadata(self) -> dict[str, Any]:
        """For the episode metadata: what the model was fed."""
        return {"size": list(self.size) if self.size else None, "filter": self.filter if self.size else None,
                "source": self.source}


def resolve_geometry(
    checkpoint_config: Mapping[str, Any],
    size: tuple[int, int] | None = None,
    image_filter: str | None = None,
) -> ImageGeometry:
    """The setup's size and filter where given, else what the checkpoint records
    (`resize_short_side`: a bilinear square, as its training pipeline made), else unresized."""
    recorded = checkpoint_config.get(RESIZE_KEY)
    if recorded is not None and (isinstance(recorded, bool) or not isinstance(recorded, int) or recorded <= 0):
        raise ValueError(f"config key {RESIZE_KEY!r} must be a positive integer or null, got {recorded!r}")
    if size is not None:
        return ImageGeometry(tuple(size), image_filter or "bilinear", "setup (policy.image_size)")
    if recorded is not None:
        return ImageGeometry((recorded, recorded), image_filter or "bilinear", f"checkpoint ({RESIZE_KEY} {recorded})")
    return ImageGeometry(None, image_filter or "bilinear")


@dataclass(frozen=True, slots=True)
class Patches:
    """One preprocessed view: flattened patches and its (t, h, w) patch grid."""

    pixel_values: torch.Tensor  # [t*h*w, 3 * temporal_patch * patch * patch], float32
    grid_thw: torch.Tensor  # [1, 3], int64


class ImagePreprocessor:
    """RGB uint8 frame -> `Patches`: the checkpoint's geometry, then the reference's processor."""

    def __init__(self, processor: Qwen2VLImageProcessorPil, geometry: ImageGeometry = ImageGeometry()) -> None:
        self.processor = processor
        self.geometry = geometry
        self.merge_length = int(processor.merge_size) ** 2

    @classmethod
    def from_base_model(cls, base_model_dir: str | Path, geometry: ImageGeometry = ImageGeometry()) -> ImagePreprocessor:
        return cls(Qwen2VLImageProcessorPil.from_pretrained(str(base_model_dir), local_files_only=True), geometry)

    def __call__(self, rgb: np.ndarray) -> Patches:
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected an HxWx3 uint8 image, got shape {rgb.shape} dtype {rgb.dtype}")
        image = self.geometry.apply(Image.fromarray(rgb))
        out = self.processor(images=[image], return_tensors="pt")
        grid = out["image_grid_thw"].to(torch.long)
        return Patches(pixel_values=out["pixel_values"], grid_thw=grid)

    def num_tokens(self, patches: Patches) -> int:
        """Language-model tokens a view becomes after the spatial merge."""
        return int(patches.grid_thw.prod()) // self.merge_length

    def tokens_for(self, width: int, height: int) -> int:
        """Tokens a `width` x `height` frame becomes, without preprocessing one."""
        fed_width, fed_height = self.geometry.fed_size(width, height)
        p = self.processor
        factor = int(p.patch_size) * int(p.merge_size)
        resized_height, resized_width = smart_resize(
            fed_height, fed_width, factor=factor, min_pixels=p.size["shortest_edge"], max_pixels=p.size["longest_edge"]
        )
        return (resized_height // int(p.patch_size)) * (resized_width // int(p.patch_size)) // self.merge_length


class VisionEncoder:
    """Merged patch embeddings of one view (the tower's `pooler_output`, not DeepStack).

    Holds a Qwen3-VL vision tower, either the reasoner's own (same device) or a copy on
    the actor's device, so the wrist path never waits on the language model.
    """

    def __init__(self, visual: torch.nn.Module) -> None:
        self.visual = visual
        self.device = next(visual.parameters()).device
        self.dtype = next(visual.parameters()).dtype

    @torch.inference_mode()
    def __call__(self, patches: Patches) -> torch.Tensor:
        pixel_values = patches.pixel_values.to(self.device, self.dtype, non_blocking=True)
        grid = patches.grid_thw.to(self.device)
        return self.visual(pixel_values, grid_thw=grid).pooler_output  # [tokens, out_hidden]
