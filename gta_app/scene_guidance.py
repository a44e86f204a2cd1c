"""What an operator would point at in a seeded layout: an object's box in the primary view,
its grasp point, the expert's path to it, as guidance in primary-image pixels; and the
primary view itself at the layout's start, as the camera shows it before the arm moves.

Evaluation puts this guidance on an episode's intended object, and the layout pretraining
writes the same guidance into its instructions, so both say "that one" the same way.
"""

from __future__ import annotations

import numpy as np

from drivers.piper.kinematics import flange_pose
from drivers.sim.expert import grasp_point, plan_pick
from drivers.sim.geometry import FINGER_CENTER_Z_M
from drivers.sim.layout import Layout
from drivers.sim.scene import SceneObject, SimScene
from gta_app.config import AppConfig, ConfigError
from gta_app.guidance import GuidanceError, guidance_from_flags
from gta_app.scene import camera_models
from gta_core.messages import Box, Guidance
from gta_core.names import PRIMARY

GUIDANCE_KINDS = ("box", "point", "trace")
TRACE_POINTS = 5  # the reference's future gripper path has five points


def start_scene(config: AppConfig, layout: Layout) -> SimScene:
    """The layout's scene with the arm still at its start joints, gripper closed."""
    start = np.array(layout.start_q_rad)
    return SimScene(layout.objects, config.scene.table_height_m, arm_state=lambda: (start, 0.0),
                    appearance=layout.appearance, fk_variant=config.arm.fk_variant)


def primary_view(config: AppConfig, layout: Layout) -> np.ndarray:
    """The primary camera's RGB image of the layout at its start."""
    return start_scene(config, layout).render(camera_models(config)[PRIMARY])


def primary_box(config: AppConfig, layout: Layout, name: str) -> Box:
    """Where the primary camera sees object `name` at the layout's start, in pixels."""
    pixels = start_scene(config, layout).project_object(name, camera_models(config)[PRIMARY])
    if pixels is None:
        raise ConfigError(f"layout {layout.seed}: {name!r} is outside the primary camera's view; no guidance for it")
    return Box(*pixels)


def grasp_pixel(config: AppConfig, obj: SceneObject) -> tuple[float, float]:
    """The primary-image pixel of the point the scripted expert grasps `obj` at."""
    u, v = camera_models(config)[PRIMARY].project(grasp_point(obj, config.scene.table_height_m)[None])[0]
    return float(u), float(v)


def tcp_path(config: AppConfig, layout: Layout, obj: SceneObject) -> np.ndarray:
    """Where the scripted pick takes the grasp centre, from the start pose to the grasp:
    TRACE_POINTS points evenly in time, in the base frame."""
    plan = plan_pick(obj, config.scene.table_height_m, np.array(layout.start_q_rad), config.arm.fk_variant)
    grasp_s = plan.segments[1].end_s  # the end of the descent onto the object
    points = []
    for t in np.linspace(0.0, grasp_s, TRACE_POINTS):
        q, _ = plan.at(float(t))
        points.append((flange_pose(q, config.arm.fk_variant) @ np.array([0.0, 0.0, FINGER_CENTER_Z_M, 1.0]))[:3])
    return np.array(points)


def guidance_flags(config: AppConfig, layout: Layout, name: str, phrase: str, kind: str, box: Box) -> dict[str, str]:
    """Guidance of `kind` (box, point or trace) on object `name`, as `gta-app run` flags."""
    if kind == "box":
        return {"box": f"{box.x1:.0f},{box.y1:.0f},{box.x2:.0f},{box.y2:.0f}", "object_phrase": phrase}
    obj = layout.named(name)
    if kind == "point":
        u, v = grasp_pixel(config, obj)
        return {"point": f"{u:.0f},{v:.0f}", "object_phrase": phrase}
    if kind == "trace":
        pixels = camera_models(config)[PRIMARY].project(tcp_path(config, layout, obj))
        return {"trace": ";".join(f"{u:.0f},{v:.0f}" for u, v in pixels)}
    raise ValueError(f"unknown guidance kind {kind!r}; kinds: {', '.join(GUIDANCE_KINDS)}")


def guidance_on(config: AppConfig, layout: Layout, name: str, phrase: str, kind: str, box: Box) -> tuple[Guidance, str]:
    """The guidance of `kind` on `name` read by the flags' own parser (same rules), and the
    flags as typed."""
    flags = guidance_flags(config, layout, name, phrase, kind, box)
    primary = config.cameras[PRIMARY]
    try:
        guidance = guidance_from_flags((primary.width, primary.height), **flags)
    except GuidanceError as exc:
        raise ConfigError(f"layout {layout.seed}: guidance on {name!r}: {exc}") from None
    typed = " ".join(f"--{key.replace('_phrase', '')} {value}" for key, value in flags.items())
    return guidance, typed
