"""Demonstrations rendered offline: the scripted expert's picks on seeded layouts of the simulated cell.

A recorded demonstration costs its length in real time, and an export of 150 of them 11 GB.
The same pick planned by the expert (`drivers.sim.expert.plan_pick`) and followed as the
simulated follower follows its leader costs milliseconds, and any frame's two views render
on demand, so the head can learn from thousands of layouts. Each episode is drawn as the
layout pretraining draws its samples (`training.layouts`, seeds from `DEMO_SEED_BASE`):
look-alikes named by the same words, the target among them drawn at random and decided by
guidance on most such episodes (unguided: the one furthest left), the chain of thought the
pick box and the affordance point. What a layout sample lacks, an episode adds:

- The arm moves as the app can move it. The expert's moves are timed so that their peak
  joint speed stays under the setup's `limits.max_velocity_rad_s` (the safety filter clamps
  any faster command, and a head taught faster motion than the arm makes meets states it
  never saw), and its states are the follower's (`follow`: the firmware's lag, those speed
  limits, the gripper's travel, the fingers stopping on the object), 30 rows a second, held
  for a chunk's span after the lift so every moving frame has a whole chunk after it.
- The fingers are told to close `SQUEEZE_M` past the object's width, and stop at it. The
  head's gripper target is the opening it learnt, and an opening of exactly the object's
  width, reached a little late, leaves the fingers beside it as the arm lifts; a target past
  it closes them on it. So the chunks (`DemoEpisode.targets`) carry the squeeze, and the
  arm state and the views (`DemoEpisode.states`) the fingers stopped on the object, as the
  firmware reports them: taught that the lift starts once the fingers read 5 mm past the
  width, a head that sees them stopped at it asks for "a little more, then lift" forever.
- The expert's pauses are cut out (the settling before the fingers close, the fingers
  stopped on the object before the lift). The head's chunks are the states to come, and a
  state that stands still says nothing of how long it has stood: taught "wait 0.2 s, then
  close", a head that replans every 0.1 s from the same state waits forever (at the
  paper's rates the arm stopped above the cup with its fingers open).
- `CORRECTION` of the episodes start part-way to another object, as when an operator's
  guidance redirects the arm: the head learns to turn toward its target from anywhere on
  the way.
- Each frame's chain of thought and regions are that frame's: the pick box follows the
  object once it is held, and the arm is in the views.
"""

from __future__ import annotations

import dataclasses
import functools
import random
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.piper.kinematics import MAX_JOINT_SPEED_RAD_S
from drivers.piper.sim import GRIPPER_SPEED_M_S, LAG_S
from drivers.sim.expert import PickPlan, plan_pick
from drivers.sim.scene import SceneObject, SimScene
from gta_app.config import AppConfig
from gta_app.export import DEG_PER_RAD, RATE_HZ, joint_norm_stats
from gta_app.policy.action_space import JointSpace
from gta_app.policy.cot import format_cot
from gta_app.policy.prompt import to_model_box
from gta_app.scene import camera_models, table_height_m
from gta_app.training.data import Episode, EpisodeSamples, Sample
from gta_app.training.layouts import LayoutData, LayoutDraw
from gta_core.messages import Box, CoT
from gta_core.names import PRIMARY, WRIST

DEMO_SEED_BASE = 2_000_000  # far from the layout pretraining's seeds and from every evaluation's
CORRECTION = 0.3
SMOOTHSTEP_PEAK = 1.5  # an eased move's peak speed over its mean
SPEED_MARGIN = 0.9
SQUEEZE_M = 0.005
PAUSE_EPS = 1e-4  # rad or m a row: less is standing still
STEPS_PER_ROW = 7  # the follower's control cycle, 210 Hz: the firmware's 200 Hz rounded to whole steps per row


@dataclass(frozen=True)
class DemoEpisode:
    """Episode i: its drawn layout and target, and the follower over the pick."""

    draw: LayoutDraw
    states: np.ndarray  # [T, 7] rad x6, gripper m, at RATE_HZ: as the follower reports them
    targets: np.ndarray  # [T, 7] the same with the gripper as it was told to close: the chunks' rows


def follow(plan: PickPlan, q0: np.ndarray, gripper0_m: float, width_m: float, seconds: float,
           max_velocity_rad_s: np.ndarray | float = MAX_JOINT_SPEED_RAD_S) -> tuple[np.ndarray, np.ndarray]:
    """(states, targets), each [T, 7] at RATE_HZ, of the follower tracking `plan` from
    (q0, gripper0_m) for `seconds`: first-order lag and the speed cap on the joints (the
    firmware's, or the app's lower one), the gripper at its fastest travel. Once the descent
    is done the fingers stop on the object (`width_m`) in `states`, and go on to
    `SQUEEZE_M` past it in `targets`. Before the plan's end a row that has not moved
    `PAUSE_EPS` from the last one kept is left out: the pauses are cut."""
    dt = 1.0 / (RATE_HZ * STEPS_PER_ROW)
    grasp_s = plan.segments[1].end_s
    q, gripper = np.array(q0, dtype=np.float64), float(gripper0_m)
    vmax = np.minimum(max_velocity_rad_s, MAX_JOINT_SPEED_RAD_S)
    states: list[list[float]] = []
    targets: list[list[float]] = []
    for n in range(round(seconds * RATE_HZ) * STEPS_PER_ROW):
        t = n * dt
        target = [*q, gripper]
        if n % STEPS_PER_ROW == 0 and (not targets or t >= plan.duration_s
                                       or np.abs(np.subtract(target, targets[-1])).max() > PAUSE_EPS):
            targets.append(target)
            states.append([*q, max(gripper, width_m) if t >= grasp_s else gripper])
        target_q, target_gripper = plan.at(t)
        q = q + np.clip((target_q - q) / LAG_S, -vmax, vmax) * dt
        step = float(np.clip(target_gripper - gripper, -GRIPPER_SPEED_M_S * dt, GRIPPER_SPEED_M_S * dt))
        floor = width_m - SQUEEZE_M if t >= grasp_s else 0.0
        gripper = max(gripper + step, min(gripper, floor))
    return np.array(states), np.array(targets)


class SimDemoData(EpisodeSamples):
    """`count` demonstrations of the scripted expert on seeded layouts, rendered on demand."""

    def __init__(self, config: AppConfig, count: int, num_actions: int,
                 chunk_seconds: float = JointSpace.chunk_seconds) -> None:
        if count < 1:
            raise ValueError("--sim-demos must be at least 1")
        self.config, self.count = config, count
        self.layouts = LayoutData(config, count, num_actions, seed_base=DEMO_SEED_BASE)
        self.kinds, self.resize_short_side = self.layouts.kinds, self.layouts.resize_short_side
        self.cameras = camera_models(config)
        self.demos = [self._demo(i) for i in range(count)]
        episodes = [Episode(Path(f"demo-{i}"), d.draw.task, d.targets, {}, None) for i, d in enumerate(self.demos)]
        stats = joint_norm_stats([np.column_stack([d.targets[:, :6] * DEG_PER_RAD, d.targets[:, 6]]) for d in self.demos])
        self._views = functools.lru_cache(maxsize=8)(self._render)
        super().__init__(episodes, stats, num_actions, chunk_seconds, True, self.source[0])

    @property
    def source(self) -> list[str]:
        return [f"demonstrations of the simulated cell's expert, rendered: {self.count} from seed {DEMO_SEED_BASE}"]

    def _demo(self, i: int) -> DemoEpisode:
        draw = self.layouts.draw(i)
        layout, table = draw.layout, table_height_m(self.config)
        variant = self.config.arm.fk_variant
        rng = np.random.default_rng([DEMO_SEED_BASE, i, 1])
        limits = np.array(self.config.limits.max_velocity_rad_s)
        speed = float(limits.min()) / SMOOTHSTEP_PEAK * SPEED_MARGIN  # every move's peak under the app's limit

        def pick(obj: SceneObject, q: np.ndarray, gripper: float, seconds_after: float | None) -> tuple[np.ndarray, np.ndarray]:
            plan = plan_pick(obj, table, q, variant, approach_speed_rad_s=speed)
            until = plan.segments[0].end_s if seconds_after is None else plan.duration_s + seconds_after
            return follow(plan, q, gripper, obj.width_m, until, limits)

        q0, gripper0 = np.array(layout.start_q_rad), 0.0
        others = [n for n in layout.names if n != draw.target]
        if others and rng.random() < CORRECTION:  # part-way to another object when the episode starts
            rows, _ = pick(layout.named(others[int(rng.integers(len(others)))]), q0, gripper0, None)  # its approach
            start = rows[int(rng.integers(len(rows) // 4, len(rows)))]
            q0, gripper0 = start[:6], float(start[6])
        return DemoEpisode(draw, *pick(layout.named(draw.target), q0, gripper0, JointSpace.chunk_seconds))

    def _render(self, e: int, frame: int) -> tuple[np.ndarray, np.ndarray, CoT, tuple, int | None]:
        """Frame `frame` of episode e: both views, its CoT, and every object's region in the
        primary view (the scene replayed from the first row, so grasping happens as it did)."""
        demo = self.demos[e]
        layout, states = demo.draw.layout, demo.states
        row = [0]
        scene = SimScene(layout.objects, table_height_m(self.config),
                         arm_state=lambda: (states[row[0], :6], float(states[row[0], 6])),
                         appearance=layout.appearance, fk_variant=self.config.arm.fk_variant)
        for row[0] in range(frame + 1):
            scene.update()
        image_size = self.layouts.image_size
        boxes = {n: Box(*b) for n in layout.names if (b := scene.project_object(n, self.cameras[PRIMARY])) is not None}
        seen = list(boxes)
        regions = tuple((self.kinds.index(self.layouts.words[n]), to_model_box(boxes[n], image_size)) for n in seen)
        target = demo.draw.target
        picked = seen.index(target) if target in seen else None
        pick = None if picked is None else (self.layouts.words[target], regions[picked][1])
        cot = CoT(pick=pick, affordance=demo.draw.cot.affordance)
        return scene.render(self.cameras[PRIMARY]), scene.render(self.cameras[WRIST]), cot, regions, picked

    def instruction(self, i: int, rng: random.Random | None = None) -> str:
        """Sample i's instruction: its episode's task, guidance written in (drawn with the episode)."""
        return self.demos[self.index[i][0]].draw.instruction

    def sample(self, i: int) -> Sample:
        e, frame = self.index[i]
        primary, wrist, cot, regions, picked = self._views(e, frame)
        episode = self.episodes[e]
        chunk = self.trajectory(episode, frame)[1:]
        proprio = self.trajectory(dataclasses.replace(episode, states=self.demos[e].states), frame)[0]
        return Sample(e, frame, self.demos[e].draw.task, format_cot(cot), primary, wrist, proprio, chunk, regions, picked)
