"""The scripted expert behind the policy contract: it plans its pick once per epoch, from the
arm's measured joints at that epoch's first action, and reads the plan along the clock."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from runtime_fakes import FakeArm

from drivers.sim.expert import plan_pick
from gta_app.config import load_config
from gta_app.eval.expert import DT_S, ExpertPolicy
from gta_app.scene import scene_objects
from gta_core import clock
from gta_core.messages import CoT, ReasoningState

CONFIG = load_config()
TARGET = "red cup"
Q_START = (0.0, 0.2, -0.3, 0.0, 0.3, 0.0)
Q_HELD = (0.1, 0.6, -0.7, 0.0, 0.5, 0.0)  # where a guidance change found the arm


def reasoning(epoch: int) -> ReasoningState:
    return ReasoningState(epoch + 1, epoch, clock.wall_ns(), "pick the red cup", "", CoT(), None)


def first_actions(policy: ExpertPolicy, arm: FakeArm, epoch: int) -> np.ndarray:
    chunk = policy.act(None, arm.state(), reasoning(epoch))  # type: ignore[arg-type]  # the expert reads no image
    return np.asarray(chunk.actions[0])


def test_a_new_epoch_plans_anew_from_where_the_arm_is_and_then_keeps_that_plan() -> None:
    objects = {o.name: o for o in scene_objects(CONFIG)}
    scene = SimpleNamespace(objects=objects, table_height_m=CONFIG.scene.table_height_m)
    policy = ExpertPolicy(lambda: scene, TARGET, fk_variant=CONFIG.arm.fk_variant, paced=False)
    expected = {q: plan_pick(objects[TARGET], scene.table_height_m, np.array(q), CONFIG.arm.fk_variant)
                for q in (Q_START, Q_HELD)}
    with clock.use(clock.SimulatedClock(origin_ns=1_800_000_000 * 10**9, step_ns=5_000_000)) as simulated:
        first = first_actions(policy, FakeArm(q=Q_START), epoch=0)
        simulated.sleep(2.0)  # the plan goes on along the clock while the arm is held
        later = first_actions(policy, FakeArm(q=Q_HELD), epoch=0)
        replanned = first_actions(policy, FakeArm(q=Q_HELD), epoch=1)
        simulated.sleep(0.5)
        kept = first_actions(policy, FakeArm(q=Q_START), epoch=1)  # the arm moved: the epoch's plan stays
    start, held = expected[Q_START], expected[Q_HELD]
    np.testing.assert_allclose(first, np.append(*start.at(DT_S)), atol=1e-9)
    np.testing.assert_allclose(later, np.append(*start.at(2.0 + DT_S)), atol=1e-9)
    np.testing.assert_allclose(replanned, np.append(*held.at(DT_S)), atol=1e-9)
    np.testing.assert_allclose(kept, np.append(*held.at(0.5 + DT_S)), atol=1e-9)
    assert np.abs(replanned - later).max() > 0.05  # the old plan would have put the arm elsewhere
