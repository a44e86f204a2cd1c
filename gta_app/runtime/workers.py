"""The two model threads: the reasoner (slow, primary camera) and the actor (fast, wrist camera).

Neither touches a driver's write path: the reasoner publishes ReasoningStates into the cache,
the actor turns the newest one of the current epoch into action chunks and submits them to
the control loop. A model exception ends that worker with a fault event and nothing else;
the control loop's reasoning and chunk watchdogs then hold the arm.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from drivers.base import Arm, Camera
from gta_app.policy.action_space import ee6d_to_poses
from gta_app.policy.contract import Acts, Reasons
from gta_app.runtime.anchoring import anchored
from gta_app.runtime.control import ControlLoop
from gta_core.clock import wall_ns
from gta_core.messages import ActionChunk, ArmState, Event, Frame, ReasoningState, frozen_array
from gta_core.slots import Directive, DirectiveHolder, ReasoningCache

WAIT_S = 0.1  # how long a worker waits for input before re-checking its stop event
RATE_SMOOTHING = 0.2  # weight of the newest cycle in the moving averages

IkSolver = Callable[[np.ndarray, np.ndarray], "np.ndarray | None"]


def ee6d_chunk_to_joints(
    chunk: ActionChunk, q_seed: np.ndarray, ik: IkSolver, gripper_open_m: float
) -> tuple[ActionChunk | None, str | None]:
    """Turn an ee6d chunk (N x 10: xyz m, rot6d, P(gripper closed)) into a joint chunk (N x 7).

    Each pose is solved by `ik(pose_4x4, seed)` seeded from the previous solution (the first
    from the measured joints), so consecutive targets stay on one IK branch. The gripper is
    closed (0 m) where the head says closed with probability above 0.5, else `gripper_open_m`.
    The chunk is cut at the first unreachable pose, so the loop holds at the last reachable
    target once the cut chunk runs out. Returns (chunk, or None when nothing is reachable;
    the reason it was cut, or None).
    """
    actions = np.asarray(chunk.actions, dtype=np.float64)
    if actions.ndim != 2 or actions.shape[1] != 10:
        raise ValueError(f"ee6d chunk actions must be N x 10 (xyz, rot6d, gripper), got shape {actions.shape}")
    joints = np.empty((len(actions), 7))
    seed = np.asarray(q_seed, dtype=np.float64)
    reason = None
    solved = 0
    finite = np.isfinite(actions).all(axis=1)
    poses, closed = ee6d_to_poses(np.where(finite[:, None], actions, 0.0))
    for k in range(len(actions)):
        if not finite[k]:
            reason = f"ee6d action {k} of {len(actions)} is not finite; holding at the last reachable target"
            break
        q = ik(poses[k], seed)
        if q is None:
            xyz = ", ".join(f"{v:.3f}" for v in actions[k, :3])
            reason = (
                f"ee6d pose {k} of {len(actions)} (xyz {xyz} m) is unreachable; holding at the last reachable target"
            )
            break
        joints[k, :6] = q
        joints[k, 6] = 0.0 if closed[k] > 0.5 else gripper_open_m
        seed = joints[k, :6]
        solved += 1
    if solved == 0:
        return None, reason
    converted = ActionChunk(
        source_stamp_ns=chunk.source_stamp_ns,
        reasoning_version=chunk.reasoning_version,
        epoch=chunk.epoch,
        dt=chunk.dt,
        actions=frozen_array(joints[:solved]),
        timings=chunk.timings,
    )
    return converted, reason


class InjectedFault(RuntimeError):
    """Raised inside a worker's loop by `crash_at_s` to exercise the real failure path."""


@dataclass(frozen=True)
class WorkerStats:
    name: str
    alive: bool
    cycles: int
    rate_hz: float  # moving average of completed cycles per second
    latency_ms: float  # moving average of the model call
    last_latency_ms: float
    error: str | None


class Worker:
    """A stoppable thread that repeats one cycle, timing it, and turns a crash into an event.

    A cycle is three steps, so the same worker also runs on simulated time, where its result
    appears a modelled latency after its inputs were taken (`gta_app/runtime/simulated.py`):
    `_inputs` takes what the model needs (waiting up to a timeout; None for nothing yet),
    `_compute` calls the model, `_deliver` hands the result on.

    `warm_up` runs on the worker's own thread, on its own stream, before the first cycle:
    CUDA graphs are captured there, by the thread that replays them; what it returns (what
    was captured, or why not) becomes a `policy` event. `ready` is set once it has returned
    (or raised, which ends the worker with a fault event).
    """

    name = "worker"

    def __init__(
        self,
        *,
        on_event: Callable[[Event], None] | None,
        num_threads: int | None,
        device: str | None,
        crash_at_s: float | None,
        stop_event: threading.Event | None,
        warm_up: Callable[[], str | None] | None = None,
    ) -> None:
        self._on_event = on_event
        self._num_threads = num_threads
        self._device = device
        self._stream: Any = None  # this thread's CUDA stream when `device` is a GPU
        self._warm_up = warm_up
        self.ready = threading.Event()
        self.crash_at_s = crash_at_s
        self._stop = stop_event or threading.Event()
        self._thread: threading.Thread | None = None
        self._cycles = 0
        self._rate_hz = 0.0
        self._latency_ms = 0.0
        self._last_latency_ms = 0.0
        self._last_done: float | None = None
        self.error: str | None = None

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError(f"{self.name} already started")
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Ask the loop to end and wait for the model call in flight to return."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        """Prepared and not failed: on its thread while that runs (or stepped on simulated time, with none)."""
        thread = self._thread
        return self.error is None and self.ready.is_set() and (thread is None or thread.is_alive())

    def stats(self) -> WorkerStats:
        return WorkerStats(
            self.name, self.alive, self._cycles, self._rate_hz, self._latency_ms, self._last_latency_ms, self.error
        )

    def _run(self) -> None:
        try:
            self.prepare()
            started = time.monotonic()
            while not self._stop.is_set():
                if self.crash_at_s is not None and time.monotonic() - started >= self.crash_at_s:
                    raise self.injected_crash()
                inputs = self._inputs(WAIT_S)
                if inputs is None:
                    continue
                begin = time.perf_counter()
                result = self._compute(inputs)
                done = time.perf_counter()
                self.record_cycle(done - begin, done)
                if result is not None:
                    self._deliver(result)
        except Exception as error:
            self.fail(error)
        finally:
            self.ready.set()

    def prepare(self) -> None:
        """The thread's torch settings, then the warm-up; `ready` once done."""
        self._set_up_thread()
        note = self._warm_up() if self._warm_up is not None else None
        if note is not None:
            self._emit("policy", note)
        self.ready.set()

    def injected_crash(self) -> InjectedFault:
        return InjectedFault(f"injected {self.name} crash at {self.crash_at_s:g} s")

    def fail(self, error: Exception) -> None:
        """The worker ends: its error is kept and said as a fault event."""
        self.error = f"{type(error).__name__}: {error}"
        self._emit("fault", f"{self.name} stopped: {self.error}")

    def _set_up_thread(self) -> None:
        """Thread-local torch settings: the intra-op thread budget and this worker's CUDA stream."""
        if self._num_threads is None and not (self._device or "").startswith("cuda"):
            return
        if self._num_threads is not None:
            torch.set_num_threads(self._num_threads)
        if (self._device or "").startswith("cuda"):
            # The current stream is per thread: one of its own lets the two workers overlap on one GPU.
            self._stream = torch.cuda.Stream(self._device)
            torch.cuda.set_stream(self._stream)

    def record_cycle(self, latency_s: float, done_s: float) -> None:
        """Count a cycle that took `latency_s` and ended at `done_s` (seconds on any one clock)."""
        self._last_latency_ms = latency_s * 1e3
        a = RATE_SMOOTHING if self._cycles else 1.0
        self._latency_ms += a * (self._last_latency_ms - self._latency_ms)
        if self._last_done is not None:
            b = RATE_SMOOTHING if self._rate_hz else 1.0
            self._rate_hz += b * (1.0 / max(done_s - self._last_done, 1e-9) - self._rate_hz)
        self._last_done = done_s
        self._cycles += 1

    def _emit(self, kind: str, message: str) -> None:
        if self._on_event is not None:
            self._on_event(Event(stamp_ns=wall_ns(), kind=kind, message=message))

    def _inputs(self, timeout: float) -> Any:
        raise NotImplementedError

    def _compute(self, inputs: Any) -> Any:
        raise NotImplementedError

    def _deliver(self, result: Any) -> None:
        raise NotImplementedError


class ReasonerWorker(Worker):
    """Newest primary frame + current task/guidance/epoch -> policy.reason -> cache."""

    name = "reasoner"

    def __init__(
        self,
        policy: Reasons,
        camera: Camera,
        directives: DirectiveHolder,
        cache: ReasoningCache,
        *,
        on_reasoning: Callable[[ReasoningState], None] | None = None,
        on_event: Callable[[Event], None] | None = None,
        num_threads: int | None = None,
        device: str | None = None,
        crash_at_s: float | None = None,
        stop_event: threading.Event | None = None,
        warm_up: Callable[[], str | None] | None = None,
        prime_s: float | None = None,
    ) -> None:
        super().__init__(
            on_event=on_event, num_threads=num_threads, device=device, crash_at_s=crash_at_s, stop_event=stop_event,
            warm_up=self._prepare,
        )
        self._prepare_policy = warm_up
        self._prime_s = prime_s
        self._policy = policy
        self._camera = camera
        self._directives = directives
        self._cache = cache
        self._on_reasoning = on_reasoning
        self._seq = 0

    def _prepare(self) -> str | None:
        """The policy's warm-up, then, with `prime_s`, one unpublished thought about the first
        live primary frame (waited for up to `prime_s`). A draft-decoding policy then checks
        its first published thought against this scene rather than against the warm-up's blank
        view (42 forward passes instead of about 200 for the simulated cell's checkpoint), so
        the first cycle the reasoning watchdog times is a steady one."""
        note = self._prepare_policy() if self._prepare_policy is not None else None
        if self._prime_s is not None:
            frame = self._camera.wait_newer(0, self._prime_s)
            if frame is not None:
                self._seq = frame.seq  # the first published thought is of a newer frame
                self._policy.reason(frame, self._directives.current(), version=0)
        return note

    def _inputs(self, timeout: float) -> tuple[Frame, Directive, int] | None:
        frame = self._camera.wait_newer(self._seq, timeout)
        if frame is None:
            return None
        self._seq = frame.seq
        return frame, self._directives.current(), self._cache.next_version()

    def _compute(self, inputs: tuple[Frame, Directive, int]) -> ReasoningState:
        frame, directive, version = inputs
        state = self._policy.reason(frame, directive, version=version)
        if self._stream is not None:
            self._stream.synchronize()  # the features are complete before another stream reads them
        return state

    def _deliver(self, state: ReasoningState) -> None:
        self._cache.publish(state)
        if self._on_reasoning is not None:
            self._on_reasoning(state)


class ActorWorker(Worker):
    """Newest wrist frame + arm state + reasoning of the current epoch -> policy.act -> control loop.

    It runs at its own rate on the newest wrist frame there is, never waiting for a newer
    one: a chunk made from a fresh arm state and a frame a few ms old beats one that waited
    for the camera.

    With `ik` set the policy emits ee6d chunks (N x 10), converted here to joint targets
    seeded from the measured joints (IK is too slow for the control tick); the control
    loop's safety filter then treats them like any joint chunk. With `primary_camera` set
    (dual-frequency checkpoints) the newest primary frame is passed too. With `anchor_s` each
    joint chunk's start is pulled onto the arm state it was planned from (`anchoring.py`).
    """

    name = "actor"

    def __init__(
        self,
        policy: Acts,
        wrist_camera: Camera,
        arm: Arm,
        cache: ReasoningCache,
        control_loop: ControlLoop,
        *,
        epoch: Callable[[], int] | None = None,
        steps: int = 10,
        ik: IkSolver | None = None,
        gripper_open_m: float = 0.07,
        on_chunk: Callable[[ActionChunk], None] | None = None,
        on_event: Callable[[Event], None] | None = None,
        num_threads: int | None = None,
        device: str | None = None,
        crash_at_s: float | None = None,
        stop_event: threading.Event | None = None,
        primary_camera: Camera | None = None,
        warm_up: Callable[[], str | None] | None = None,
        anchor_s: float = 0.0,
    ) -> None:
        super().__init__(
            on_event=on_event, num_threads=num_threads, device=device, crash_at_s=crash_at_s, stop_event=stop_event,
            warm_up=warm_up,
        )
        self._policy = policy
        self._anchor_s = anchor_s
        self._camera = wrist_camera
        self._primary = primary_camera
        self._arm = arm
        self._cache = cache
        self._control = control_loop
        self._epoch = epoch
        self._steps = steps
        self._ik = ik
        self._gripper_open_m = gripper_open_m
        self._on_chunk = on_chunk
        self._unreachable: str | None = None

    def _inputs(self, timeout: float) -> tuple[Frame, ArmState, ReasoningState, Frame | None] | None:
        epoch = self._epoch() if self._epoch is not None else 0
        reasoning = self._cache.wait_epoch(epoch, timeout)
        if reasoning is None:
            return None
        frame = self._camera.latest() or self._camera.wait_newer(0, timeout)
        arm_state = self._arm.state()
        if frame is None or arm_state is None:
            return None
        primary = None
        if self._primary is not None:
            primary = self._primary.latest()
            if primary is None:
                return None
        return frame, arm_state, reasoning, primary

    def _compute(self, inputs: tuple[Frame, ArmState, ReasoningState, Frame | None]) -> ActionChunk | None:
        frame, arm_state, reasoning, primary = inputs
        if self._primary is None:
            chunk = self._policy.act(frame, arm_state, reasoning, steps=self._steps)
        else:
            chunk = self._policy.act(frame, arm_state, reasoning, steps=self._steps, primary_frame=primary)
        joints = chunk if self._ik is None else self._to_joints(chunk, arm_state)
        if joints is None or not self._anchor_s:
            return joints
        return anchored(joints, np.append(arm_state.q, arm_state.gripper_m), self._anchor_s)

    def _deliver(self, chunk: ActionChunk) -> None:
        self._control.submit(chunk)
        if self._on_chunk is not None:
            self._on_chunk(chunk)

    def _to_joints(self, chunk: ActionChunk, arm_state: ArmState) -> ActionChunk | None:
        assert self._ik is not None
        converted, reason = ee6d_chunk_to_joints(chunk, arm_state.q, self._ik, self._gripper_open_m)
        if reason is not None and self._unreachable is None:
            self._emit("hold", f"actor: {reason}")
        self._unreachable = reason
        return converted
