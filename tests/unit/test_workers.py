import dataclasses
import gc
import io
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from polling import wait_until
from runtime_fakes import FakeArm, FakeCamera, arm_limits

from drivers.piper.kinematics import flange_pose, inverse_kinematics
from gta_app.config import load_config
from gta_app.policy.action_space import rot6d_from_matrix
from gta_app.policy.prompt import directive_holder
from gta_app.recording import payloads
from gta_app.recording.reader import open_recording
from gta_app.recording.subscriber import RecorderSubscriber
from gta_app.recording.writer import Recorder
from gta_app.runtime.control import ControlLoop
from gta_app.runtime.safety import SafetyFilter, Watchdogs
from gta_app.runtime.session import RunOptions, Session
from gta_app.runtime.workers import ActorWorker, ReasonerWorker, ee6d_chunk_to_joints
from gta_core.clock import wall_ns
from gta_core import names
from gta_core.messages import ActionChunk, Box, CoT, Guidance, Point, ReasoningState, frozen_array
from gta_core.slots import ReasoningCache


SIZE = (64, 48)  # FakeCamera's frames


class FakePolicy:
    """Answers reason/act like the real Policy (`Reasons`, `Acts`), optionally failing on a given call."""

    def __init__(self, fail_reason_at=None, fail_act_at=None):
        self.reason_calls = []
        self.act_calls = []
        self.fail_reason_at = fail_reason_at
        self.fail_act_at = fail_act_at
        self.threads_seen = []

    def reason(self, frame, directive, *, version):
        self.reason_calls.append((frame.seq, directive.task, directive.guidance, version, directive.epoch))
        self.threads_seen.append(torch.get_num_threads())
        if self.fail_reason_at is not None and len(self.reason_calls) >= self.fail_reason_at:
            raise RuntimeError("CUDA error: an illegal memory access was encountered")
        time.sleep(0.01)
        return ReasoningState(version, directive.epoch, frame.stamp_ns, directive.instruction, "", None, None,
                              guidance=directive.guidance)

    def act(self, wrist_frame, arm_state, reasoning, *, steps=10, primary_frame=None):
        self.act_calls.append((wrist_frame.seq, reasoning.version, reasoning.epoch, steps))
        if self.fail_act_at is not None and len(self.act_calls) >= self.fail_act_at:
            raise ValueError("head produced 6 actions, expected 100")
        time.sleep(0.002)
        start = np.append(arm_state.q, arm_state.gripper_m)
        actions = start + np.arange(30)[:, None] * 0.001
        return ActionChunk(wrist_frame.stamp_ns, reasoning.version, reasoning.epoch, 1 / 30, frozen_array(actions))


class Submissions:
    def __init__(self):
        self.chunks = []

    def submit(self, chunk):
        self.chunks.append(chunk)


def feed(camera, stop, period=0.01):
    def run():
        while not stop.is_set():
            camera.push()
            time.sleep(period)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_reasoner_publishes_versions_with_the_current_epoch_and_respects_its_thread_budget():
    camera, cache = FakeCamera("primary"), ReasoningCache()
    holder = directive_holder("pick up the cube", image_size=SIZE)
    policy = FakePolicy()
    published = []
    stop = threading.Event()
    feeder = feed(camera, stop)
    worker = ReasonerWorker(policy, camera, holder, cache, on_reasoning=published.append, num_threads=1)
    worker.start()
    assert wait_until(lambda: len(published) >= 3)
    guided = Guidance(point=Point(12, 34))
    holder.update(guidance=guided)
    assert wait_until(lambda: published[-1].epoch == 1)
    worker.stop()
    stop.set()
    feeder.join()
    versions = [s.version for s in published]
    assert versions == sorted(set(versions)) and cache.latest().version == versions[-1]
    assert any(call[2] == guided and call[4] == 1 for call in policy.reason_calls)
    assert set(policy.threads_seen) == {1}
    stats = worker.stats()
    assert stats.cycles == len(published) and stats.rate_hz > 0 and stats.latency_ms >= 10 and not stats.alive


def test_a_thought_that_lands_after_newer_guidance_is_recorded_under_its_own(tmp_path):
    """The operator boxes another object while the reasoner is thinking: the thought's record
    and its overlay keep the box it was made under; the next thought has the new one."""
    old, new = Box(4, 4, 20, 20, "cube"), Box(40, 10, 60, 40, "cube")
    holder, cache, camera = directive_holder("pick up the cube", Guidance(pick=old), image_size=SIZE), ReasoningCache(), FakeCamera("primary")
    thinking, finish = threading.Event(), threading.Event()

    class SlowPolicy(FakePolicy):
        def reason(self, frame, directive, *, version):
            thinking.set()
            finish.wait(5.0)
            state = super().reason(frame, directive, version=version)
            return dataclasses.replace(state, cot=CoT())

    path = tmp_path / "late.mcap"
    with Recorder(path, {"task": "pick up the cube"}) as recorder:
        worker = ReasonerWorker(SlowPolicy(), camera, holder, cache,
                                on_reasoning=RecorderSubscriber(recorder, SIZE).on_reasoning)
        worker.start()
        camera.push()
        assert thinking.wait(5.0)
        holder.update(guidance=Guidance(pick=new))  # typed while the first thought is under way
        finish.set()
        camera.push()
        assert wait_until(lambda: (latest := cache.latest()) is not None and latest.epoch == 1)
        worker.stop()
    with open_recording(path) as recording:
        thoughts = [payloads.reasoning_from_json(m.data) for m in recording.messages(names.REASONING)]
        drawn = [[[(p.x, p.y) for p in shape.points] for shape in m.data.points]
                 for m in recording.messages(names.ANNOTATIONS)]
    first, *later = thoughts
    assert (first.epoch, first.guidance.pick) == (0, old)
    assert later and all((t.epoch, t.guidance.pick) == (1, new) for t in later)
    corners = lambda b: [(b.x1, b.y1), (b.x2, b.y1), (b.x2, b.y2), (b.x1, b.y2)]  # noqa: E731
    assert drawn[0] == [corners(old)] and all(shapes == [corners(new)] for shapes in drawn[1:])


def test_actor_only_acts_on_reasoning_of_the_current_epoch():
    wrist, cache, arm = FakeCamera("wrist"), ReasoningCache(), FakeArm()
    holder = directive_holder("pick up the cube", image_size=SIZE)
    holder.update(task="stack the cubes")  # epoch 1
    cache.publish(ReasoningState(1, 0, wall_ns(), "old", "", None, None))
    policy, loop = FakePolicy(), Submissions()
    stop = threading.Event()
    feeder = feed(wrist, stop)
    worker = ActorWorker(policy, wrist, arm, cache, loop, epoch=lambda: holder.epoch, steps=7)
    worker.start()
    time.sleep(0.2)
    assert loop.chunks == []
    cache.publish(ReasoningState(2, 1, wall_ns(), "new", "", None, None))
    assert wait_until(lambda: len(loop.chunks) >= 3)
    worker.stop()
    stop.set()
    feeder.join()
    assert {(c.reasoning_version, c.epoch) for c in loop.chunks} == {(2, 1)}
    assert all(call[3] == 7 for call in policy.act_calls)
    seqs = [call[0] for call in policy.act_calls]
    assert seqs == sorted(seqs)  # always the newest wrist frame


def test_actor_runs_at_its_own_rate_on_the_newest_wrist_frame():
    wrist, cache, arm = FakeCamera("wrist"), ReasoningCache(), FakeArm()
    cache.publish(ReasoningState(1, 0, wall_ns(), "", "", None, None))
    policy, loop = FakePolicy(), Submissions()
    worker = ActorWorker(policy, wrist, arm, cache, loop)
    worker.start()
    time.sleep(0.05)
    assert loop.chunks == []  # no wrist frame yet
    wrist.push()  # one frame and no more: a camera far slower than the actor
    assert wait_until(lambda: len(loop.chunks) >= 5)
    wrist.push()
    assert wait_until(lambda: policy.act_calls[-1][0] == 2)
    worker.stop()
    assert {call[0] for call in policy.act_calls} == {1, 2}


def test_actor_passes_the_newest_primary_frame_when_given_the_primary_camera():
    class DualPolicy(FakePolicy):
        def act(self, wrist_frame, arm_state, reasoning, *, steps=10, primary_frame=None):
            self.primaries.append(primary_frame)
            return super().act(wrist_frame, arm_state, reasoning, steps=steps)

    primary, wrist, cache, arm = FakeCamera("primary"), FakeCamera("wrist"), ReasoningCache(), FakeArm()
    cache.publish(ReasoningState(1, 0, wall_ns(), "go", "", None, None))
    policy, loop = DualPolicy(), Submissions()
    policy.primaries = []
    stop = threading.Event()
    feeders = [feed(primary, stop), feed(wrist, stop)]
    worker = ActorWorker(policy, wrist, arm, cache, loop, primary_camera=primary)
    worker.start()
    assert wait_until(lambda: len(loop.chunks) >= 3)
    worker.stop()
    stop.set()
    for feeder in feeders:
        feeder.join()
    assert all(p is not None and p.camera == "primary" for p in policy.primaries)
    seqs = [p.seq for p in policy.primaries]
    assert seqs == sorted(seqs)  # always the newest at the time of the call


@pytest.mark.parametrize("which", ["reasoner", "actor"])
def test_a_model_crash_becomes_a_fault_event_and_the_worker_stops(which):
    camera, wrist, cache, arm = FakeCamera("primary"), FakeCamera("wrist"), ReasoningCache(), FakeArm()
    holder = directive_holder("pick", image_size=SIZE)
    events = []
    stop = threading.Event()
    feeders = [feed(camera, stop), feed(wrist, stop)]
    policy = FakePolicy(fail_reason_at=3 if which == "reasoner" else None, fail_act_at=2 if which == "actor" else None)
    reasoner = ReasonerWorker(policy, camera, holder, cache, on_event=events.append)
    actor = ActorWorker(policy, wrist, arm, cache, Submissions(), on_event=events.append)
    reasoner.start()
    actor.start()
    crashed = reasoner if which == "reasoner" else actor
    assert wait_until(lambda: not crashed.alive)
    expected = {
        "reasoner": "reasoner stopped: RuntimeError: CUDA error: an illegal memory access was encountered",
        "actor": "actor stopped: ValueError: head produced 6 actions, expected 100",
    }[which]
    assert [(e.kind, e.message) for e in events] == [("fault", expected)]
    survivor = actor if which == "reasoner" else reasoner
    assert survivor.alive
    for worker in (reasoner, actor):
        worker.stop()
    stop.set()
    for f in feeders:
        f.join()
    assert crashed.stats().error == expected.split("stopped: ")[1]


def test_injected_reasoner_crash_makes_the_control_loop_hold_on_stale_reasoning():
    camera, wrist, cache = FakeCamera("primary"), FakeCamera("wrist"), ReasoningCache()
    arm = FakeArm()
    arm.follow = True
    holder = directive_holder("pick", image_size=SIZE)
    events = []
    safety = SafetyFilter(arm_limits(), Watchdogs(reasoning_s=0.3, frame_s=0, chunk_s=0))
    loop = ControlLoop(arm, safety, blend_s=0.05, ease_in_s=0.05, reasoning=cache, on_event=events.append)
    stop = threading.Event()
    feeders = [feed(camera, stop), feed(wrist, stop)]
    policy = FakePolicy()
    reasoner = ReasonerWorker(policy, camera, holder, cache, on_event=events.append, crash_at_s=0.2)
    actor = ActorWorker(policy, wrist, arm, cache, loop, on_event=events.append)
    loop.start()
    reasoner.start()
    actor.start()
    assert wait_until(lambda: any(e.kind == "watchdog" for e in events))
    held_at = len(arm.commands)
    time.sleep(0.1)
    for worker in (reasoner, actor):
        worker.stop()
    loop.stop()
    stop.set()
    for f in feeders:
        f.join()
    kinds = [(e.kind, e.message.split(":")[0]) for e in events]
    assert kinds[:2] == [("fault", "reasoner stopped"), ("watchdog", "reasoning watchdog")]
    assert events[0].message == "reasoner stopped: InjectedFault: injected reasoner crash at 0.2 s"
    tail = arm.command_array()[held_at:]
    assert len(tail) > 5 and np.allclose(tail, tail[0])  # holding, still commanding
    assert loop.stats().chunks_started > 0


def ee6d_actions(joint_path, closed):
    rows = []
    for q, c in zip(joint_path, closed, strict=True):
        pose = flange_pose(q)
        rows.append(np.concatenate([pose[:3, 3], rot6d_from_matrix(pose[:3, :3]), [c]]))
    return np.array(rows)


def test_ee6d_chunk_becomes_joint_targets_and_is_cut_at_an_unreachable_pose():
    q0 = np.array([0.1, 1.2, -1.1, 0.1, 0.3, 0.2])
    path = [q0 + k * np.array([0.01, 0.005, -0.005, 0.0, 0.01, 0.0]) for k in range(8)]
    actions = ee6d_actions(path, [0.1, 0.2, 0.9, 0.9, 0.1, 0.1, 0.1, 0.1])
    actions[5, :3] = [2.0, 0.0, 0.5]  # two metres out: beyond the arm's reach
    chunk = ActionChunk(123, 4, 2, 1 / 30, frozen_array(actions))
    joints, reason = ee6d_chunk_to_joints(chunk, q0, inverse_kinematics, gripper_open_m=0.07)
    assert reason == "ee6d pose 5 of 8 (xyz 2.000, 0.000, 0.500 m) is unreachable; holding at the last reachable target"
    assert joints.actions.shape == (5, 7)
    assert (joints.source_stamp_ns, joints.reasoning_version, joints.epoch) == (123, 4, 2)
    for k in range(5):
        assert np.allclose(flange_pose(joints.actions[k, :6])[:3, 3], flange_pose(path[k])[:3, 3], atol=2e-4)
    assert joints.actions[:, 6].tolist() == [0.07, 0.07, 0.0, 0.0, 0.07]
    nothing, why = ee6d_chunk_to_joints(ActionChunk(1, 1, 0, 1 / 30, frozen_array(actions[5:])), q0,
                                        inverse_kinematics, 0.07)
    assert nothing is None and why.startswith("ee6d pose 0 of 3")


class Ee6dPolicy(FakePolicy):
    """Acts in ee6d: the flange pose of the measured joints, nudged; far away when told to."""

    def __init__(self):
        super().__init__()
        self.unreachable = False

    def act(self, wrist_frame, arm_state, reasoning, *, steps=10, primary_frame=None):
        self.act_calls.append(wrist_frame.seq)
        path = [np.asarray(arm_state.q) + k * 0.01 for k in range(4)]
        actions = ee6d_actions(path, [0.9] * 4)
        if self.unreachable:
            actions[:, :3] = [3.0, 0.0, 0.0]
        return ActionChunk(wrist_frame.stamp_ns, reasoning.version, reasoning.epoch, 1 / 30, frozen_array(actions))


def test_actor_converts_ee6d_chunks_and_reports_an_unreachable_target_once():
    wrist, cache = FakeCamera("wrist"), ReasoningCache()
    arm = FakeArm(q=(0.1, 1.2, -1.1, 0.1, 0.3, 0.2))
    cache.publish(ReasoningState(1, 0, wall_ns(), "", "", None, None))
    policy, loop, events = Ee6dPolicy(), Submissions(), []
    stop = threading.Event()
    feeder = feed(wrist, stop)
    worker = ActorWorker(policy, wrist, arm, cache, loop, ik=inverse_kinematics, gripper_open_m=0.07,
                         on_event=events.append)
    worker.start()
    assert wait_until(lambda: len(loop.chunks) >= 2)
    policy.unreachable = True
    assert wait_until(lambda: len(policy.act_calls) >= len(loop.chunks) + 4)
    worker.stop()
    stop.set()
    feeder.join()
    assert all(c.actions.shape == (4, 7) for c in loop.chunks)
    assert np.allclose(loop.chunks[0].actions[:, :6], [np.asarray(arm.q) + k * 0.01 for k in range(4)], atol=1e-3)
    assert loop.chunks[0].actions[:, 6].tolist() == [0.0] * 4  # P(closed) 0.9 -> closed
    assert [(e.kind, e.message) for e in events] == [
        ("hold", "actor: ee6d pose 0 of 4 (xyz 3.000, 0.000, 0.000 m) is unreachable; "
                 "holding at the last reachable target")
    ]


def test_a_worker_that_cannot_set_up_its_device_reports_a_fault():
    events = []
    worker = ReasonerWorker(FakePolicy(), FakeCamera("primary"), directive_holder("pick", image_size=SIZE), ReasoningCache(),
                            on_event=events.append, device="cuda:7")
    worker.start()
    assert wait_until(lambda: not worker.alive)
    assert len(events) == 1 and events[0].kind == "fault" and events[0].message.startswith("reasoner stopped: ")


class FakeCuda:
    """Records the streams made and set, per thread, in place of torch.cuda's."""

    def __init__(self, monkeypatch):
        self.made, self.current = [], {}
        fake = self

        class Stream:
            def __init__(self, device):
                self.device = device
                fake.made.append((threading.current_thread().name, device))

            def synchronize(self):
                pass

        monkeypatch.setattr(torch.cuda, "Stream", Stream)
        monkeypatch.setattr(torch.cuda, "set_stream", lambda s: self.current.__setitem__(
            threading.current_thread().name, s))


def test_each_worker_warms_up_on_its_own_thread_and_stream_before_its_first_cycle(monkeypatch):
    cuda = FakeCuda(monkeypatch)
    camera, cache, events = FakeCamera("primary"), ReasoningCache(), []
    policy = FakePolicy()
    warmed = []

    def warm_up():
        warmed.append((threading.current_thread().name, cuda.current.get("reasoner"), len(policy.reason_calls)))
        return "reasoner: captured"

    worker = ReasonerWorker(policy, camera, directive_holder("pick", image_size=SIZE), cache, on_event=events.append,
                            device="cuda:1", warm_up=warm_up)
    worker.start()
    assert worker.ready.wait(2.0)
    camera.push()
    assert wait_until(lambda: cache.latest() is not None)
    worker.stop()
    assert cuda.made == [("reasoner", "cuda:1")]
    stream = cuda.current["reasoner"]
    assert warmed == [("reasoner", stream, 0)]  # on the worker's thread and stream, before any cycle
    assert [(e.kind, e.message) for e in events] == [("policy", "reasoner: captured")]


def test_the_reasoner_thinks_once_about_the_first_frame_unpublished_before_it_is_ready():
    camera, cache, policy = FakeCamera("primary"), ReasoningCache(), FakePolicy()
    first = camera.push()
    worker = ReasonerWorker(policy, camera, directive_holder("pick", image_size=SIZE), cache, prime_s=1.0)
    worker.start()
    assert worker.ready.wait(2.0)
    assert policy.reason_calls == [(first.seq, "pick", Guidance(), 0, 0)] and cache.latest() is None
    time.sleep(0.05)
    assert len(policy.reason_calls) == 1  # the primed frame is not thought about again
    newer = camera.push()
    assert wait_until(lambda: cache.latest() is not None)
    worker.stop()
    assert policy.reason_calls[1][0] == newer.seq and cache.latest().version == 1


def test_priming_waits_at_most_prime_s_for_a_frame_and_the_worker_runs_without_it():
    camera, cache, policy = FakeCamera("primary"), ReasoningCache(), FakePolicy()
    worker = ReasonerWorker(policy, camera, directive_holder("pick", image_size=SIZE), cache, prime_s=0.2)
    began = time.monotonic()
    worker.start()
    assert worker.ready.wait(2.0) and time.monotonic() - began < 1.0
    assert policy.reason_calls == []
    camera.push()
    assert wait_until(lambda: cache.latest() is not None)
    worker.stop()


def test_a_failing_warm_up_ends_the_worker_with_a_fault_and_still_sets_ready():
    events = []

    def warm_up():
        raise RuntimeError("out of memory")

    worker = ActorWorker(FakePolicy(), FakeCamera("wrist"), FakeArm(), ReasoningCache(), Submissions(),
                         on_event=events.append, warm_up=warm_up)
    worker.start()
    assert worker.ready.wait(2.0) and wait_until(lambda: not worker.alive)
    assert [(e.kind, e.message) for e in events] == [("fault", "actor stopped: RuntimeError: out of memory")]


class PreparedPolicy(FakePolicy):
    """What the session's worker start reads of a `RuntimePolicy`."""

    action_mode = "joint"
    needs_primary_frame = False
    speculative = False
    on_note = None

    def __init__(self):
        super().__init__()
        self.prepared = []

    def prepare_reasoner(self, image_size, task):
        self.prepared.append(("reasoner", threading.current_thread().name, image_size, task))

    def prepare_actor(self, image_size, *, steps=10):
        time.sleep(0.2)  # a slow capture: a reasoner warming up beside it would finish first
        self.prepared.append(("actor", threading.current_thread().name, image_size, steps))


def test_the_session_gives_each_worker_its_device_and_warms_it_up_on_its_thread(monkeypatch):
    cuda = FakeCuda(monkeypatch)
    config = load_config(None, {"policy.reasoner_device": "cuda:0", "policy.actor_device": "cuda:1",
                                "policy.flow_steps": 6})
    session = Session(config, RunOptions(task="pick"), stdout=io.StringIO())
    session.policy = PreparedPolicy()
    session.cell = SimpleNamespace(cameras={"primary": FakeCamera("primary"), "wrist": FakeCamera("wrist")},
                                   arm=FakeArm())
    session.cache, session.control = ReasoningCache(), Submissions()
    try:
        session.start_workers()  # returns once both have warmed up, the actor first: one capture at a time
        assert session.policy.prepared == [("actor", "actor", (640, 480), 6),
                                           ("reasoner", "reasoner", (640, 480), "pick")]
    finally:
        session.reasoner.stop()
        session.actor.stop()
        gc.unfreeze()
    assert sorted(cuda.made) == [("actor", "cuda:1"), ("reasoner", "cuda:0")]


def test_on_simulated_time_each_result_appears_its_latency_after_its_inputs_were_taken():
    """The reasoner's and the actor's results land exactly `latency` of simulated time after their
    inputs, however long the model call really took; the next cycle starts at once."""
    from gta_app.runtime.simulated import ModelledWorker
    from gta_core import clock
    from gta_core.clock import SimulatedClock

    sim = SimulatedClock(10**18, 5_000_000)
    primary, wrist, cache = FakeCamera("primary"), FakeCamera("wrist"), ReasoningCache()
    holder, arm, loop = directive_holder("pick up the cube", image_size=SIZE), FakeArm(), Submissions()
    policy = FakePolicy()  # each call really sleeps 2-10 ms: simulated time must not see it
    published: list[tuple[int, int]] = []  # (simulated publish time, frame stamp)
    reasoner = ReasonerWorker(policy, primary, holder, cache,
                              on_reasoning=lambda s: published.append((clock.wall_ns(), s.source_stamp_ns)))
    actor = ActorWorker(policy, wrist, arm, cache, loop, epoch=lambda: holder.epoch)
    workers = [ModelledWorker(reasoner, 0.5), ModelledWorker(actor, 0.1)]
    sim.add(lambda now: (primary.push(now), wrist.push(now)))  # a frame every step, before the workers look
    for modelled in workers:
        modelled.worker.prepare()
        sim.add(modelled.tick)
    with clock.use(sim):
        clock.sleep(2.0)
    # A thought every 0.5 s, each published 0.5 s after the frame it was made from.
    assert [t - stamp for t, stamp in published] == [500_000_000] * len(published) and len(published) == 3
    assert np.all(np.diff([t for t, _ in published]) == 500_000_000)
    # The actor starts once the first thought is out, then submits a chunk every 0.1 s of simulated time.
    first = published[0][0]
    assert len(loop.chunks) == int((sim.wall_ns() - first) / 100_000_000)
    assert all(c.source_stamp_ns <= first + k * 100_000_000 for k, c in enumerate(loop.chunks))
    stats = reasoner.stats()
    assert stats.alive and stats.latency_ms == pytest.approx(500.0) and stats.rate_hz == pytest.approx(2.0)
    assert workers[1].compute_s > 0  # real time was spent, none of it simulated


def test_on_simulated_time_an_injected_crash_ends_the_worker_at_its_simulated_moment():
    from gta_app.runtime.simulated import ModelledWorker
    from gta_core import clock
    from gta_core.clock import SimulatedClock

    sim = SimulatedClock(10**18, 5_000_000)
    camera, cache, events = FakeCamera("primary"), ReasoningCache(), []
    reasoner = ReasonerWorker(FakePolicy(), camera, directive_holder("t", image_size=SIZE), cache, on_event=events.append,
                              crash_at_s=1.2)
    modelled = ModelledWorker(reasoner, 0.5)
    sim.add(lambda now: camera.push(now))
    reasoner.prepare()
    sim.add(modelled.tick)
    with clock.use(sim):
        clock.sleep(3.0)
    assert not reasoner.alive and reasoner.error == "InjectedFault: injected reasoner crash at 1.2 s"
    # As on its thread, the cycle in flight at 1.2 s finishes first: the crash comes at the next
    # cycle boundary (the first tick is 5 ms in; thoughts at 0.505, 1.005 and 1.505 s).
    assert [e.kind for e in events] == ["fault"] and events[0].stamp_ns == sim.origin_ns + 1_505_000_000
    assert cache.latest().version == 3


def test_the_actor_anchors_each_chunk_on_the_arm_state_it_planned_from():
    wrist, cache, arm = FakeCamera("wrist"), ReasoningCache(), FakeArm()
    cache.publish(ReasoningState(1, 0, wall_ns(), "", "", None, None))
    policy, loop = FakePolicy(), Submissions()
    arm.q = arm.q + 0.2
    worker = ActorWorker(policy, wrist, arm, cache, loop, anchor_s=0.5)
    wrist.push()
    worker.start()
    assert wait_until(lambda: len(loop.chunks) >= 2)
    worker.stop()
    state = np.append(arm.q, arm.gripper_m)
    for chunk in loop.chunks:
        a = np.asarray(chunk.actions)
        # The fake's chunk would put the arm one step behind the state at its observation; anchored, on it.
        assert np.allclose(2 * a[0] - a[1], state) and not np.allclose(a[0], state)

