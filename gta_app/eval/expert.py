"""The scripted expert behind the runtime's policy contract (`RuntimePolicy`): the evaluation's upper anchor.

It runs inside the whole app like any checkpoint: the reasoner worker asks it to reason
(it writes no chain of thought, it knows the scene), the actor worker asks for chunks, and
the control loop, its safety filter and the watchdogs execute them. Its chunks follow the
scripted pick of the episode's intended object (`drivers.sim.expert.plan_pick`), planned
from the arm's measured joints at its first action of each epoch and then read along the
wall clock. A new epoch (typed guidance) plans anew from where the arm was held: the old
plan went on along the clock while the arm waited for the epoch's first chunk and eased into
it, and would have closed the fingers before the arm was down at the cup.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from drivers.sim.expert import PickPlan, plan_pick
from drivers.sim.cell import SceneTruth
from gta_app.policy.vision import ImageGeometry
from gta_core.clock import wall_ns
from gta_core.messages import ActionChunk, ArmState, CoT, Frame, ReasoningState, frozen_array
from gta_core.slots import Directive

NUM_ACTIONS = 100
DT_S = 1.0 / 30.0
# The workers call a policy back to back; a model takes its time, the script would not and
# would spin the interpreter lock away from the CAN and camera threads. So it keeps a pace.
REASON_PERIOD_S = 0.2
ACT_PERIOD_S = 0.1


class ExpertPolicy:
    """Picks `target` in the scene `scene()` returns (None until the cell is up)."""

    checkpoint_id = "scripted expert"
    action_mode = "joint"
    needs_primary_frame = False
    speculative = False  # no drafts: nothing to prime
    on_note: Callable[[str], None] | None = None  # it has nothing to say mid-run
    dt = DT_S
    num_actions = NUM_ACTIONS
    execution = {"reasoner": "scripted", "actor": "scripted"}
    geometry = ImageGeometry(source="scripted expert (no model)")

    def __init__(self, scene: Callable[[], SceneTruth | None], target: str, *, fk_variant: str = "2deg",
                 paced: bool = True) -> None:
        """`paced`: keep the model-like pace of a real-time run (on simulated time the modelled
        latency paces it)."""
        self._scene = scene
        self.target = target
        self._fk_variant = fk_variant
        self._lock = threading.Lock()
        self._plan: tuple[PickPlan, int, int] | None = None  # the plan, its wall-clock start and its epoch
        self._pace = {"reason": _Pace(REASON_PERIOD_S if paced else 0.0), "act": _Pace(ACT_PERIOD_S if paced else 0.0)}

    def check_image_size(self, width: int, height: int) -> None:
        """Any view size suits the expert: it reads no image."""

    def instruction_problem(self, instruction: str, image_size: tuple[int, int]) -> str | None:
        """Any instruction suits the expert: it reads no prompt."""
        return None

    def prepare_reasoner(self, image_size: tuple[int, int], task: str) -> str | None:
        return None

    def prepare_actor(self, image_size: tuple[int, int], *, steps: int = 10) -> str | None:
        return None

    def reset(self, seed: int) -> None:
        """Nothing carries over: each episode gets an expert of its own."""

    def reason(self, frame: Frame, directive: Directive, *, version: int) -> ReasoningState:
        self._pace["reason"].wait()
        return ReasoningState(version, directive.epoch, frame.stamp_ns, directive.instruction, "", CoT(), None,
                              guidance=directive.guidance)

    def act(self, wrist_frame: Frame, arm_state: ArmState, reasoning: ReasoningState, *, steps: int = 10,
            primary_frame: Frame | None = None) -> ActionChunk:
        self._pace["act"].wait()
        now = wall_ns()
        current: np.ndarray = np.append(np.asarray(arm_state.q, dtype=np.float64), arm_state.gripper_m)
        scene = self._scene()
        if scene is None:  # the app's warm-up, before the cell exists: hold where the arm is
            actions = np.tile(current, (NUM_ACTIONS, 1))
        else:
            plan, start_ns = self._planned(scene, arm_state, now, reasoning.epoch)
            t0 = (now - start_ns) / 1e9
            actions = np.array([np.append(*plan.at(t0 + (k + 1) * DT_S)) for k in range(NUM_ACTIONS)])
        return ActionChunk(now, reasoning.version, reasoning.epoch, DT_S, frozen_array(actions))

    def _planned(self, scene: SceneTruth, arm_state: ArmState, now_ns: int, epoch: int) -> tuple[PickPlan, int]:
        with self._lock:
            if self._plan is None or self._plan[2] != epoch:
                obj = scene.objects[self.target]
                plan = plan_pick(obj, scene.table_height_m, np.asarray(arm_state.q), self._fk_variant)
                self._plan = (plan, now_ns, epoch)
            return self._plan[0], self._plan[1]


class _Pace:
    """Returns from `wait` at most once per `period_s` (sleeping, so other threads run)."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._next = 0.0

    def wait(self) -> None:
        if not self.period_s:
            return
        delay = self._next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        self._next = time.monotonic() + self.period_s
