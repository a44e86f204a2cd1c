"""The offline grounding check: one thought per seeded layout, no session and no arm.

For each seed it renders the layout's primary view at the start (what the camera shows
before the arm moves), asks the policy for one thought under the episode's instruction, and
scores the pick box the chain of thought names against the simulator's truth (IoU in
primary-image pixels):

- unguided, on the `default` scenario's layout: against whichever red cup it boxes best
  (either counts, as in the closed-loop episode);
- guided, on the `two-red-cups` layout with each guidance kind on one of the twins (drawn
  by the seed, as the closed-loop episode draws it): against the guided one. A thought
  follows the guidance when its pick box has IoU >= 0.5 with the guided object's box.

Each thought starts afresh (`Policy.reset`), so no draft of an earlier layout leaks in. It
takes seconds per layout on a CPU, so every training change can be judged by it first.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from rich.table import Table

from gta_app.config import AppConfig
from gta_app.eval.scenarios import EpisodeSpec, episode_spec
from gta_app.guidance import SetPick, apply, parse_line
from gta_app.policy.cot import model_box_to_pixels
from gta_app.policy.contract import RuntimePolicy
from gta_app.policy.prompt import directive
from gta_app.scene_guidance import primary_box, primary_view
from gta_core.messages import Box, Frame, Guidance
from gta_core.names import PRIMARY

OFFLINE_KINDS = ("none", "box", "point", "trace", "typed-box")
FOLLOWS_IOU = 0.5


@dataclass(frozen=True)
class Thought:
    """One layout's thought, scored."""

    seed: int
    kind: str  # "none", or the guidance kind on a twin
    intended: str
    truth: Box  # the scored object's box in the primary view, pixels
    pick: Box | None  # the CoT's pick box in pixels; None when it names none
    iou: float
    problems: tuple[str, ...]
    seconds: float

    def as_json(self) -> dict[str, Any]:
        box = lambda b: None if b is None else [round(v, 1) for v in (b.x1, b.y1, b.x2, b.y2)]  # noqa: E731
        return {"seed": self.seed, "kind": self.kind, "intended": self.intended, "truth": box(self.truth),
                "pick": box(self.pick), "iou": round(self.iou, 4), "problems": list(self.problems),
                "seconds": round(self.seconds, 3)}


def iou(a: Box | None, b: Box) -> float:
    """Intersection over union of two pixel boxes (0 for no box)."""
    if a is None:
        return 0.0
    w = max(0.0, min(a.x2, b.x2) - max(a.x1, b.x1))
    h = max(0.0, min(a.y2, b.y2) - max(a.y1, b.y1))
    union = (a.x2 - a.x1) * (a.y2 - a.y1) + (b.x2 - b.x1) * (b.y2 - b.y1) - w * h
    return w * h / union if union > 0 else 0.0


def _guidance(spec: EpisodeSpec, image_size: tuple[int, int]) -> Guidance:
    """The episode's guidance: up front, or the line it types, read as the console reads it."""
    if spec.typed_line is None:
        return spec.guidance
    command = parse_line(spec.typed_line, image_size)
    assert isinstance(command, SetPick), spec.typed_line  # a typed box, by episode_spec's making
    return apply(command, spec.guidance)


def think(config: AppConfig, policy: RuntimePolicy, spec: EpisodeSpec, kind: str) -> Thought:
    """The policy's one thought on `spec`'s layout, scored against its truth."""
    primary = config.cameras[PRIMARY]
    image_size = (primary.width, primary.height)
    frame = Frame(PRIMARY, 0, 0, primary_view(config, spec.layout))
    given = directive(spec.task, _guidance(spec, image_size), image_size)
    policy.reset(spec.seed)
    start = time.perf_counter()
    state = policy.reason(frame, given, version=0)
    seconds = time.perf_counter() - start
    pick = None if state.cot.pick is None else Box(*model_box_to_pixels(state.cot.pick[1], image_size))
    scored = [spec.intended] if kind != "none" else sorted(spec.targets)
    truths = {name: primary_box(config, spec.layout, name) for name in scored}
    best = max(scored, key=lambda name: iou(pick, truths[name]))
    return Thought(spec.seed, kind, best, truths[best], pick, iou(pick, truths[best]), state.cot.problems, seconds)


def offline_specs(config: AppConfig, episodes: int, seed: int,
                  kinds: Sequence[str] = OFFLINE_KINDS) -> list[tuple[str, EpisodeSpec]]:
    """(kind, episode) for seeds seed .. seed + episodes - 1: the unguided `default` layout
    and the `two-red-cups` layout under each guidance kind."""
    return [(kind, episode_spec(config, "default" if kind == "none" else "two-red-cups", s, kind))
            for s in range(seed, seed + episodes) for kind in kinds]


def offline_check(config: AppConfig, policy: RuntimePolicy, *, episodes: int, seed: int,
                  say: Callable[[str], None] = lambda line: None) -> list[Thought]:
    """Every layout's thoughts, one line said per thought as it comes."""
    thoughts = []
    for kind, spec in offline_specs(config, episodes, seed):
        thought = think(config, policy, spec, kind)
        thoughts.append(thought)
        say(f"seed {thought.seed} {kind}: pick IoU {thought.iou:.2f} ({thought.seconds:.1f} s)")
    return thoughts


def offline_summary(thoughts: Sequence[Thought]) -> dict[str, Any]:
    """The figures the issue's targets name: unguided pick-box IoU (median, share >= 0.5) and,
    per guidance kind, the share of guided twin layouts whose pick box is the guided object's."""
    unguided = [t.iou for t in thoughts if t.kind == "none"]
    guided = {kind: [t.iou >= FOLLOWS_IOU for t in thoughts if t.kind == kind]
              for kind in OFFLINE_KINDS[1:] if any(t.kind == kind for t in thoughts)}
    times = [t.seconds for t in thoughts]
    return {
        "layouts": len(unguided),
        "pick_iou_median": statistics.median(unguided) if unguided else None,
        "pick_iou_ge_0_5": sum(v >= FOLLOWS_IOU for v in unguided) / len(unguided) if unguided else None,
        "follows_guidance": {kind: sum(hits) / len(hits) for kind, hits in guided.items()},
        "thought_seconds_median": statistics.median(times) if times else None,
    }


def offline_table(summary: dict[str, Any], *, checkpoint: str) -> Table:
    """The summary as the terminal shows it."""
    share = lambda v: "-" if v is None else f"{v:.0%}"  # noqa: E731
    table = Table("figure", "value", title=f"gta-app eval --offline: {summary['layouts']} layouts, {checkpoint}")
    median = summary["pick_iou_median"]
    table.add_row("pick-box IoU, median (unguided)", "-" if median is None else f"{median:.2f}")
    table.add_row(f"pick-box IoU >= {FOLLOWS_IOU} (unguided)", share(summary["pick_iou_ge_0_5"]))
    for kind, value in summary["follows_guidance"].items():
        table.add_row(f"follows guidance: {kind}", share(value))
    seconds = summary["thought_seconds_median"]
    table.add_row("one thought, median", "-" if seconds is None else f"{seconds:.2f} s")
    return table
