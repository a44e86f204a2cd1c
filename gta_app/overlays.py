"""What to draw over the primary image: the model's CoT and the operator's guidance, in pixels.

The recording (foxglove ImageAnnotations) and the live viewer (rerun) draw the same layers,
so both take them from here: CoT coordinates come back from the model's 0..1000 scale to
primary-image pixels, and the operator's guidance keeps a colour of its own.
"""

from __future__ import annotations

from typing import Any

from gta_app.policy.cot import model_box_to_pixels, model_to_pixels
from gta_core.messages import Box, CoT, Guidance, Point, Trace

RGBA = tuple[float, float, float, float]
MODEL_RGBA: RGBA = (0.0, 0.78, 1.0, 1.0)
OBJECT_RGBA: RGBA = (0.78, 0.78, 0.78, 1.0)
GUIDANCE_RGBA: RGBA = (1.0, 0.0, 0.78, 1.0)


def cot_in_pixels(cot: CoT, image_size: tuple[int, int]) -> tuple[list[Box], Guidance]:
    """The CoT's object boxes, and its pick, place, affordance and path as a pixel-space layer."""
    objects = [Box(*model_box_to_pixels(box, image_size), phrase=name or None) for name, box in cot.objects]
    pick = Box(*model_box_to_pixels(cot.pick[1], image_size), phrase=cot.pick[0] or None) if cot.pick else None
    place = Box(*model_box_to_pixels(cot.place, image_size)) if cot.place else None
    point = Point(*model_to_pixels(cot.affordance, image_size)) if cot.affordance else None
    path = tuple(model_to_pixels(p, image_size) for p in cot.gripper_path)
    trace = Trace(path) if len(path) >= 2 else None
    return objects, Guidance(point=point, pick=pick, place=place, trace=trace)


def _layer(layer: Guidance, rgba: RGBA, who: str) -> dict[str, list[Any]]:
    boxes = [(Box(b.x1, b.y1, b.x2, b.y2, f"{who} {role}" + (f": {b.phrase}" if b.phrase else "")), rgba)
             for role, b in (("pick", layer.pick), ("place", layer.place)) if b is not None]
    points = [((layer.point.x, layer.point.y), rgba, f"{who} point")] if layer.point is not None else []
    paths = [(layer.trace.points, rgba)] if layer.trace is not None else []
    return {"boxes": boxes, "points": points, "paths": paths}


def annotation_layers(cot: CoT, guidance: Guidance, image_size: tuple[int, int]) -> dict[str, list[Any]]:
    """Boxes, points and paths (with colours and labels) for the recording's annotations topic."""
    objects, model = cot_in_pixels(cot, image_size)
    layers = {"boxes": [(box, OBJECT_RGBA) for box in objects], "points": [], "paths": []}
    for part in (_layer(model, MODEL_RGBA, "model"), _layer(guidance, GUIDANCE_RGBA, "operator")):
        for key, items in part.items():
            layers[key].extend(items)
    return layers
