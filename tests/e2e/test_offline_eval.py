"""`gta-app eval --offline`: each layout's thought is scored against the simulator's truth,
the guided twin against the guided one, and the command writes the figures the targets name."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from gta_app.cli import app
from gta_app.config import load_config
from gta_app.eval.offline import OFFLINE_KINDS, iou, offline_check, offline_specs, offline_summary
from gta_app.policy.prompt import to_model_box
from gta_app.scene_guidance import primary_box
from gta_core.messages import Box, CoT, ReasoningState
from gta_core.slots import Directive

CONFIG = load_config()
SIZE = (CONFIG.cameras["primary"].width, CONFIG.cameras["primary"].height)


class Answers:
    """A policy that answers each thought with the next prepared pick box (None: no pick)."""

    def __init__(self, boxes: list[Box | None]) -> None:
        self.boxes, self.seeds, self.instructions = list(boxes), [], []

    def reset(self, seed: int) -> None:
        self.seeds.append(seed)

    def reason(self, frame, directive: Directive, *, version: int) -> ReasoningState:
        assert frame.size == SIZE and frame.rgb.any()  # the rendered view, at the setup's size
        self.instructions.append(directive.instruction)
        box = self.boxes.pop(0)
        cot = CoT() if box is None else CoT(pick=("red cup", to_model_box(box, SIZE)))
        return ReasoningState(version, 0, 0, directive.instruction, "", cot, None)


def _truths(episodes: int, seed: int) -> list[tuple[str, Box, Box | None]]:
    """(kind, the scored object's box, the other twin's box where the layout is guided)."""
    out = []
    for kind, spec in offline_specs(CONFIG, episodes, seed):
        if kind == "none":
            out.append((kind, primary_box(CONFIG, spec.layout, "red cup"), None))
        else:
            (other,) = sorted(spec.targets ^ {"red cup", "second red cup"})
            out.append((kind, primary_box(CONFIG, spec.layout, spec.intended), primary_box(CONFIG, spec.layout, other)))
    return out


def test_iou_of_known_boxes() -> None:
    a = Box(0, 0, 10, 10)
    assert iou(a, a) == 1.0
    assert iou(Box(5, 0, 15, 10), a) == pytest.approx(50 / 150)
    assert iou(Box(20, 20, 30, 30), a) == 0.0
    assert iou(None, a) == 0.0


def test_thoughts_are_scored_against_the_guided_object() -> None:
    truths = _truths(3, 40)
    assert [kind for kind, _, _ in truths] == list(OFFLINE_KINDS) * 3

    exact = Answers([box for _, box, _ in truths])
    thoughts = offline_check(CONFIG, exact, episodes=3, seed=40)
    assert exact.seeds == [t.seed for t in thoughts] == [s for s in (40, 41, 42) for _ in OFFLINE_KINDS]
    summary = offline_summary(thoughts)
    assert summary["layouts"] == 3 and summary["pick_iou_ge_0_5"] == 1.0
    assert summary["pick_iou_median"] == pytest.approx(1.0, abs=0.02)  # the model scale's truncation
    assert summary["follows_guidance"] == {kind: 1.0 for kind in OFFLINE_KINDS[1:]}
    # Each kind's guidance reached the instruction: a box tag, an affordance point, a path.
    for kind, text in zip(OFFLINE_KINDS, exact.instructions):
        marker = {"none": None, "box": "<|box_start|>", "point": "<|affordance_2d_start|>",
                  "trace": "<|gripper_path_2d_start|>", "typed-box": "<|box_start|>"}[kind]
        assert (marker in text) if marker else text == "pick the red cup", (kind, text)

    # The other twin, half a box to the side, and no pick at all: none follows.
    wrong = [box if kind == "none" else other for kind, box, other in truths]
    summary = offline_summary(offline_check(CONFIG, Answers(wrong), episodes=3, seed=40))
    assert summary["follows_guidance"] == {kind: 0.0 for kind in OFFLINE_KINDS[1:]}
    shifted = [Box(b.x1 + (b.x2 - b.x1) / 2, b.y1, b.x2 + (b.x2 - b.x1) / 2, b.y2) for _, b, _ in truths]
    thoughts = offline_check(CONFIG, Answers(shifted), episodes=3, seed=40)
    assert all(t.iou == pytest.approx(1 / 3, abs=0.03) for t in thoughts)
    assert offline_summary(thoughts)["pick_iou_ge_0_5"] == 0.0
    summary = offline_summary(offline_check(CONFIG, Answers([None] * len(truths)), episodes=3, seed=40))
    assert summary["pick_iou_median"] == 0.0 and summary["follows_guidance"]["box"] == 0.0


def test_the_command_writes_the_offline_figures(tmp_path: Path) -> None:
    target = tmp_path / "offline.json"
    result = CliRunner().invoke(app, ["eval", "--offline", "-n", "1", "--seed", "7", "--json", str(target)])
    assert result.exit_code == 0, result.output
    document = json.loads(target.read_text())
    offline = document["offline"]
    assert set(offline["follows_guidance"]) == set(OFFLINE_KINDS[1:]) and offline["layouts"] == 1
    assert 0.0 <= offline["pick_iou_median"] <= 1.0 and offline["pick_iou_ge_0_5"] in (0.0, 1.0)
    assert [t["kind"] for t in document["thoughts"]] == list(OFFLINE_KINDS)
    assert document["checkpoint"].endswith("sim-cell-policy")

    refused = CliRunner().invoke(app, ["eval", "--offline", "-n", "1", "--policy", "tiny"])
    assert refused.exit_code == 2 and "--offline scores a checkpoint's thoughts" in refused.output
