"""Interaction augmentation: guidance from the annotation written into the instruction.

The reference's `InteractionAugmenter`: with probability `AUG_RATIO` a sample gets one
mode, drawn with `MODES`' weights: the pick object's box at this frame (replacing its
phrase), the place box (for a "place" subtask: the object's last tracked box, replacing the
place phrase), both, the affordance point (after the pick phrase), or the future gripper
path (appended). The text is written by `prompt.build_instruction`, the same writer the
runtime uses for an operator's guidance, so training and deployment see the same tags.
The CoT target is unaffected: it always describes the simulator's truth.
"""

from __future__ import annotations

import random
from collections.abc import Mapping

import numpy as np

from gta_app.policy.prompt import build_instruction
from gta_app.sim_cot import DETECTOR
from gta_core.messages import Box, Guidance, Point, Trace

AUG_RATIO = 0.5
MODES: dict[str, float] = {
    "pick_box": 0.34,
    "place_box": 0.20,
    "pick_and_place": 0.20,
    "affordance_2d": 0.16,
    "gripper_path_2d": 0.10,
}


def _box(values, phrase: str | None) -> Box | None:
    if values is None or len(values) != 4 or not any(values):
        return None
    return Box(*map(float, values), phrase=phrase)


def guidance_for(annotation: Mapping, frame: int, gripper_2d: np.ndarray | None, mode: str) -> Guidance:
    """What an operator guiding this frame in `mode` would give, from the annotation."""
    labels = annotation.get("step_labels", [])
    subtasks = annotation.get("subtasks", [])
    subtask_id = labels[frame] if frame < len(labels) else 0
    if not 0 < subtask_id <= len(subtasks):
        return Guidance()
    subtask = subtasks[subtask_id - 1]
    pick_name = subtask.get("pick_object_clean")
    key = subtask.get("gripper_key_status", {})
    tracked = annotation.get("pick_object_tracking", {}).get(f"subtask_{subtask.get('id')}", {}).get("boxes", {})
    pick = place = point = trace = None
    if mode in ("pick_box", "pick_and_place"):
        pick = _box(tracked.get(str(frame)), pick_name)
    if mode in ("place_box", "pick_and_place") and key.get("action_type") == "place":
        last = [tracked[str(f)] for f in sorted(map(int, tracked), reverse=True)[:5] if _box(tracked[str(f)], None)]
        place = _box(last[0], subtask.get("place_location") or subtask.get("target_location")) if last else None
    if mode == "affordance_2d" and gripper_2d is not None and key.get("gripper_2d"):
        x, y = key["gripper_2d"]
        point = Point(int(x), int(y), phrase=pick_name)  # whole pixels, as the augmenter reads it
    if mode == "gripper_path_2d" and gripper_2d is not None:
        end = min(subtask["frame_range"][1], len(gripper_2d) - 1)
        rows = [(float(x), float(y)) for x, y in gripper_2d[frame : end + 1] if not (np.isnan(x) or np.isnan(y))]
        if frame < end and len(rows) > 1:
            trace = Trace(tuple(rows))
    return Guidance(point=point, pick=pick, place=place, trace=trace)


def augment(task: str, annotation: Mapping, frame: int, gripper_2d: np.ndarray | None, rng: random.Random) -> str:
    """The sample's instruction: the task, or with probability AUG_RATIO the task with guidance."""
    if rng.random() >= AUG_RATIO:
        return task
    mode = rng.choices(list(MODES), weights=list(MODES.values()), k=1)[0]
    image_size = tuple(annotation["detections"][DETECTOR]["image_size"])
    return build_instruction(task, guidance_for(annotation, frame, gripper_2d, mode), image_size)
