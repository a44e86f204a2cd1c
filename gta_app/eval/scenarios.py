"""What one evaluation episode asks: the seeded layout, the task, which objects count, and
the guidance an operator gives, up front or typed mid-episode.

Guidance goes on the episode's intended object, in primary-image pixels from the scene's
own projection (the box the primary camera sees it in, its grasp point, the expert's path
to it), exactly what an operator would point at on the screen.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from drivers.sim.layout import Layout
from gta_app.config import AppConfig, ConfigError
from gta_app.scene import look_alike_name, scene_layout
from gta_app.scene_guidance import guidance_on, primary_box
from gta_core.messages import Guidance

SCENARIOS = ("default", "pick-each", "two-red-cups")
GUIDANCE_MODES = ("none", "box", "point", "trace", "typed-box")
RED_CUP = "red cup"
RED_CUP_TASK = "pick the red cup"


@dataclass(frozen=True)
class EpisodeSpec:
    seed: int
    layout: Layout
    task: str
    intended: str  # the object guidance and the expert go for
    targets: frozenset[str]  # lifting any of these is a success
    guidance: Guidance = Guidance()
    guidance_flags: str | None = None  # the up-front guidance as flags, for /operator/guidance
    typed_line: str | None = None  # a console line typed mid-episode


def episode_spec(config: AppConfig, scenario: str, seed: int, guidance: str = "none") -> EpisodeSpec:
    """The episode `seed` of `scenario`; ConfigError says what the setup lacks for it."""
    if scenario not in SCENARIOS:
        raise ConfigError(f"unknown scenario {scenario!r}; scenarios: {', '.join(SCENARIOS)}")
    if guidance not in GUIDANCE_MODES:
        raise ConfigError(f"unknown guidance {guidance!r}; use one of {', '.join(GUIDANCE_MODES)}")
    if scenario == "pick-each":
        layout = scene_layout(config, seed)
        intended = layout.names[int(np.random.default_rng([seed, 1]).integers(len(layout.names)))]
        phrase = look_alike_name(config.scene.objects, intended)  # the words the image supports
        task, targets = f"pick the {phrase}", frozenset(n for n in layout.names if n in _look_alikes(config, intended))
    else:
        twins = _red_cups(config)
        if scenario == "two-red-cups" and len(twins) < 2:
            raise ConfigError(f"scenario two-red-cups needs two objects like {RED_CUP!r} (same shape and colour)")
        layout = scene_layout(config, seed, include=tuple(twins[:2]) if scenario == "two-red-cups" else (RED_CUP,))
        present = [name for name in twins if name in layout.names]
        if scenario == "two-red-cups":
            intended = present[int(np.random.default_rng([seed, 2]).integers(2))]
            targets = frozenset((intended,))
        else:
            intended, targets = RED_CUP, frozenset(present)
        task, phrase = RED_CUP_TASK, RED_CUP
    spec = EpisodeSpec(seed, layout, task, intended, targets)
    if guidance == "none":
        return spec
    box = primary_box(config, layout, intended)
    if guidance == "typed-box":
        line = f"b {box.x1:.0f} {box.y1:.0f} {box.x2:.0f} {box.y2:.0f} {phrase}"
        return replace(spec, typed_line=line)
    given, flags = guidance_on(config, layout, intended, phrase, guidance, box)
    return replace(spec, guidance=given, guidance_flags=flags)


def _look_alikes(config: AppConfig, name: str) -> list[str]:
    """Object `name` of the setup and every object that looks just like it, in the setup's order."""
    objects = config.scene.objects if config.scene else ()
    words = look_alike_name(objects, name)
    return [o.name for o in objects if look_alike_name(objects, o.name) == words]


def _red_cups(config: AppConfig) -> list[str]:
    """The setup's red cup and every object that looks just like it, the red cup first."""
    if not any(o.name == RED_CUP for o in (config.scene.objects if config.scene else ())):
        raise ConfigError(f"the scenario needs an object named {RED_CUP!r} in the setup's [[scene.objects]]")
    return _look_alikes(config, RED_CUP)
