"""The cell's scene as the setup states it: its objects and their seeded layouts, the
cameras' models, the table's height, and which object a task names.

The one owner of these facts: the runtime builds its cell from them, and the offline tools
(export, training, the simulated CoT) and the evaluation read the same truth without
importing the runtime.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import Protocol

from drivers.camera_model import CameraModel, camera_model_from_table
from drivers.sim.layout import Layout, LayoutSpec, ObjectChoice, fixed_layout, sample_layout
from drivers.sim.scene import SceneObject
from gta_app.config import AppConfig, ConfigError


def camera_models(config: AppConfig) -> dict[str, CameraModel]:
    """Every camera's model (intrinsics and pose) from the setup; validated with the setup."""
    return {name: camera_model_from_table(name, cam.model_dump()) for name, cam in config.cameras.items()}


def table_height_m(config: AppConfig) -> float:
    """The table top's height in the base frame (0 without a [scene])."""
    return config.scene.table_height_m if config.scene is not None else 0.0


def scene_objects(config: AppConfig) -> list[SceneObject]:
    if config.scene is None or not config.scene.objects:
        raise ConfigError("the simulated cell needs a [scene] section with [[scene.objects]]")
    return [SceneObject(o.name, o.shape, tuple(o.color_rgb), tuple(o.position_m), tuple(o.size_m))
            for o in config.scene.objects]


def scene_layout(config: AppConfig, seed: int, *, include: tuple[str, ...] = ()) -> Layout:
    """The simulated scene of `seed`: drawn from the setup's [scene.random] when it has one,
    else its objects where it places them. `include`: objects every layout must contain."""
    if seed < 0:
        raise ConfigError(f"seed {seed}: a layout seed is a whole number >= 0")
    objects = scene_objects(config)
    random = config.scene.random
    if random is None:
        missing = [name for name in include if name not in {o.name for o in objects}]
        if missing:
            raise ConfigError(f"the scene has no object {missing[0]!r}")
        return fixed_layout(objects, seed)
    presence = {o.name: o.presence for o in config.scene.objects}
    try:
        spec = LayoutSpec(
            tuple(ObjectChoice(o, presence[o.name]) for o in objects), random.area_x_m, random.area_y_m,
            min_gap_m=random.min_gap_m, block_yaw_rad=math.radians(random.block_yaw_deg),
            table_rgb_jitter=random.table_rgb_jitter, ambient_jitter=random.ambient_jitter,
            light_azimuth_jitter_rad=math.radians(random.light_azimuth_jitter_deg),
            start_jitter_rad=random.start_jitter_rad,
        )
        return sample_layout(spec, seed, include=include)
    except ValueError as exc:
        raise ConfigError(f"[scene.random]: {exc}") from None


def place_anchor(task: str, names: Sequence[str]) -> str | None:
    """The object a task puts its object down next to ("... and put it next to the blue cup",
    "... beside the green block"), the longest name that fits; None for a task that only picks."""
    text = " ".join(task.lower().split())
    found = [n for n in names if re.search(rf"\b(?:next to|beside) the {re.escape(n.lower())}(?![\w-])", text)]
    return max(found, key=len) if found else None


def target_object(task: str, names: Sequence[str]) -> str:
    """The scene object a task picks: the longest object name found in it as whole words
    ("pick up the second red cup" names "second red cup", not "red cup"), not counting the
    one it is put down next to."""
    text = " ".join(task.lower().split())
    anchor = place_anchor(task, names)
    if anchor is not None:
        text = re.sub(rf"\b(?:next to|beside) the {re.escape(anchor.lower())}(?![\w-])", " ", text)
    found = [n for n in names if re.search(rf"(?<![\w-]){re.escape(n.lower())}(?![\w-])", text)]
    if not found:
        raise ValueError(f"task {task!r} names no object of the simulated scene; objects: {', '.join(names)}")
    return max(found, key=len)


class Looks(Protocol):
    """What an object looks like: a setup's scene object or a drawn layout's."""

    name: str
    shape: str
    color_rgb: tuple[int, int, int]
    size_m: tuple[float, float]


def look_alike_name(objects: Sequence[Looks], name: str) -> str:
    """The words for `name` that the image supports: the shortest name of the objects that
    look just like it."""
    def looks(o: Looks) -> tuple:
        return o.shape, tuple(o.color_rgb), tuple(o.size_m)

    obj = next(o for o in objects if o.name == name)
    return min((o.name for o in objects if looks(o) == looks(obj)), key=len)
