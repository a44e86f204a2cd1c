"""CoT-only pretraining samples: seeded layouts of the simulated cell, rendered offline.

The reference trains its reasoner on chains of thought alone before the action head
(`cot_only_pretrain`). Layouts cost next to nothing to draw and render (no session, no arm
motion), so the reasoner can learn where things are from many thousands of them before it
sees a demonstration. Each sample is one layout (seed `LAYOUT_SEED_BASE + i`, far from the
seeds evaluations use) at its start, one object to pick and, often, guidance on it:

- Objects that look alike (same shape and colour: "red cup" and "second red cup") are
  named by the same words, the shortest of their names, in the task and in the CoT; no
  label says what the image cannot show.
- When the target has a look-alike in the layout, guidance decides which one it is on
  `GUIDED_TWIN` of the samples (box, point and trace in equal shares); unguided, the
  target is the look-alike furthest left in the primary view, a rule the image can tell.
  Other targets carry guidance on `GUIDED_OTHER` of the samples.
- The chain of thought is the part the head needs and the image supports: the pick box
  and the grasp's affordance point (every other part of the grammar is absent, which the
  grammar allows). The guidance and the CoT agree on the target.
- Each sample also carries every object's kind and box in the primary view
  (`patch_truth`), the dense target that keeps the vision tower's tokens saying what
  stands where.
"""

from __future__ import annotations

import functools
import random
from dataclasses import dataclass

import numpy as np

from drivers.piper.kinematics import GRIPPER_MAX_M, JOINT_LOWER_RAD, JOINT_UPPER_RAD
from drivers.sim.layout import Layout
from gta_app.config import AppConfig, ConfigError
from gta_app.export import COLUMNS, STATS_UNITS
from gta_app.policy.action_space import ACTION_DIMS
from gta_app.policy.cot import format_cot
from gta_app.policy.prompt import build_instruction, to_model_box, to_model_point
from gta_app.scene import look_alike_name, scene_layout
from gta_app.scene_guidance import GUIDANCE_KINDS, grasp_pixel, guidance_on, primary_box, primary_view
from gta_app.training.data import Sample
from gta_app.training.patch_truth import Region
from gta_core.messages import CoT, Guidance
from gta_core.names import PRIMARY

LAYOUT_SEED_BASE = 1_000_000
GUIDED_TWIN = 0.9
GUIDED_OTHER = 0.3
TWIN_TARGET = 0.6  # the share of layouts with look-alikes whose target is one of them
MAX_REDRAWS = 20


@dataclass(frozen=True)
class LayoutDraw:
    """What sample i is: its layout, the object to pick, the task's words and the guidance."""

    layout: Layout
    target: str
    task: str
    guidance: Guidance
    instruction: str
    cot: CoT
    regions: tuple[Region, ...]  # every object's kind and box in the primary view
    picked: int  # the target's place in `regions`


class LayoutData:
    """`count` rendered layouts of the simulated cell as CoT-only samples."""

    has_cot = True

    def __init__(self, config: AppConfig, count: int, num_actions: int, resize_short_side: int | None = 256,
                 seed_base: int = LAYOUT_SEED_BASE) -> None:
        if count < 1:
            raise ValueError("--layouts must be at least 1")
        self.config, self.count, self.num_actions, self.seed_base = config, count, num_actions, seed_base
        self.resize_short_side = resize_short_side
        self._cached_draw = functools.lru_cache(maxsize=4096)(self._first_fitting)  # instruction and sample share a draw
        primary = config.cameras[PRIMARY]
        self.image_size = (primary.width, primary.height)
        objects = config.scene.objects if config.scene else ()
        self.words = {o.name: look_alike_name(objects, o.name) for o in objects}
        self.kinds = tuple(sorted(set(self.words.values())))  # what the regions' kinds index
        # No demonstrations yet: the head's normalisation spans the arm's whole range until
        # the demonstrations' own statistics replace it.
        self.joint_norm_stats = {"q01": [*JOINT_LOWER_RAD.tolist(), 0.0], "q99": [*JOINT_UPPER_RAD.tolist(), GRIPPER_MAX_M],
                                 "joint_indices": list(range(7)), "names": COLUMNS, "units": STATS_UNITS,
                                 "num_frames": 0, "num_episodes": 0}

    @property
    def source(self) -> list[str]:
        return [f"layouts of the simulated cell: {self.count} from seed {self.seed_base}"]

    def __len__(self) -> int:
        return self.count

    def draw(self, i: int) -> LayoutDraw:
        """Sample i: the layout of seed `seed_base` + i, or, where that seed's objects do not
        fit the area or one stands outside the primary view, of the next seed i + k * count."""
        return self._cached_draw(i)

    def _first_fitting(self, i: int) -> LayoutDraw:
        for k in range(MAX_REDRAWS):
            try:
                return self._draw(i, self.seed_base + i + k * self.count)
            except ConfigError:
                continue
        raise ConfigError(f"layout sample {i}: no seed of {MAX_REDRAWS} tried gave a layout with every object in view")

    def _draw(self, i: int, seed: int) -> LayoutDraw:
        rng = np.random.default_rng([self.seed_base, i])
        layout = scene_layout(self.config, seed)
        twins = [n for n in layout.names if sum(self.words[m] == self.words[n] for m in layout.names) > 1]
        pool = twins if twins and rng.random() < TWIN_TARGET else list(layout.names)
        target = pool[int(rng.integers(len(pool)))]
        look_alikes = [n for n in layout.names if self.words[n] == self.words[target]]
        boxes = {n: primary_box(self.config, layout, n) for n in layout.names}  # every object in view
        phrase = self.words[target]
        guided = rng.random() < (GUIDED_TWIN if len(look_alikes) > 1 else GUIDED_OTHER)
        guidance = Guidance()
        if guided:
            kind = GUIDANCE_KINDS[int(rng.integers(len(GUIDANCE_KINDS)))]
            guidance, _ = guidance_on(self.config, layout, target, phrase, kind, boxes[target])
        elif len(look_alikes) > 1:
            target = min(look_alikes, key=lambda n: boxes[n].x1 + boxes[n].x2)
        task = f"pick the {phrase}"
        cot = CoT(pick=(phrase, to_model_box(boxes[target], self.image_size)),
                  affordance=to_model_point(*grasp_pixel(self.config, layout.named(target)), self.image_size))
        regions = tuple((self.kinds.index(self.words[n]), to_model_box(boxes[n], self.image_size)) for n in layout.names)
        return LayoutDraw(layout, target, task, guidance, build_instruction(task, guidance, self.image_size), cot,
                          regions, layout.names.index(target))

    def instruction(self, i: int, rng: random.Random | None = None) -> str:
        """Sample i's instruction, guidance written in (drawn with the sample, not by `rng`)."""
        return self.draw(i).instruction

    def sample(self, i: int) -> Sample:
        drawn = self.draw(i)
        dims = ACTION_DIMS["joint"]
        return Sample(i, 0, drawn.task, format_cot(drawn.cot), primary_view(self.config, drawn.layout), None,
                      np.zeros(dims, np.float32), np.zeros((self.num_actions, dims), np.float32), drawn.regions,
                      drawn.picked)
