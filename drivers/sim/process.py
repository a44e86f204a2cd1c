"""The simulated hardware in a process of its own, as a real arm's firmware runs on the arm.

A real Piper keeps its 200 Hz feedback whatever the host does, and a RealSense streams on
its own. Run as threads of the app's process, the simulated firmware, renderers and bus
would wait behind the models for the one interpreter lock and miss their own deadlines. So
`SimHardware` starts them in a child process (`python -m drivers.sim.process`): the firmware
on a `CanHub` bus the app's unchanged `PiperArm` reaches through python-can
(`drivers/can_ipc.py`), each camera's frames in shared memory (`drivers/shm_camera.py`), and
for demonstrations the scripted expert as the leader arm on the same bus.

What the app may ask of the simulated world besides its devices (the scene's truth for the
evaluation's judge, a new layout, a calibration board, an injected fault, a demonstration)
goes over a control socket as pickled calls. The child serves until told to stop, or until
that socket ends: when the app dies, even by SIGKILL, the kernel closes its end and the
child stops everything and exits, leaving nothing behind.
"""

from __future__ import annotations

import os
import pickle
import socket
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from drivers.camera_model import CameraModel
from drivers.can_ipc import INTERFACE, CanHub, unique_channel
from drivers.shm_camera import FrameRing, SharedMemoryCamera, announce
from drivers.sim.cell import SimCell, camera_named
from drivers.sim.expert import SimExpert
from drivers.sim.scene import Appearance, SceneObject, SceneState, SimCamera, SimScene
from gta_core.messages import Event, Frame

START_TIMEOUT_S = 30.0
CALL_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 5.0
CHILD_SWITCH_INTERVAL_S = 0.0005  # the firmware's 5 ms cycle must not wait behind a renderer
STDERR_TAIL_CHARS = 2000
LEADER_SILENCE = "leader_silence"  # the one fault of the hardware's own beside the firmware's


class SimHardwareError(RuntimeError):
    """The simulated hardware process failed to start, died, or refused a request."""


@dataclass(frozen=True)
class CameraSpec:
    name: str
    model: CameraModel
    fps: float


@dataclass(frozen=True)
class ExpertSpec:
    """The scripted expert as the leader arm: its speed and gripper effort."""

    speed_percent: int
    gripper_effort_nm: float


@dataclass(frozen=True)
class HardwareSpec:
    """Everything the child needs to build the cell: the scene, the arm, the cameras."""

    objects: tuple[SceneObject, ...]
    appearance: Appearance
    table_height_m: float
    q0: np.ndarray
    seed: int
    fk_variant: str
    cameras: tuple[CameraSpec, ...]
    expert: ExpertSpec | None = None
    realtime_priority: int | None = None  # of the firmware's, the leader's and the bus's threads


class SimHardware:
    """The app's handle on the simulated hardware process; see the module docstring.

    The arm is reached as `interface`:`channel` like any Piper; `camera(name)` is the driver
    of one view. `objects`, `table_height_m`, `update()` and `project_object()` are the
    scene's truth (the `SceneTruth` of `drivers.sim.cell`); `inject` and `freeze` inject
    faults on the hardware's side; `demonstrate` and `expert_busy` drive the scripted expert.
    """

    interface = INTERFACE

    def __init__(self, spec: HardwareSpec, *, on_event: Callable[[Event], None] | None = None) -> None:
        self.spec = spec
        self.channel = unique_channel()
        self.objects: Mapping[str, SceneObject] = {o.name: o for o in spec.objects}
        self.table_height_m = spec.table_height_m
        self._on_event = on_event
        self._process: subprocess.Popen | None = None
        self._conn: Connection | None = None
        self._stderr: Any = None
        # Each view's driver exists from now; every start gives it a fresh ring and notice socket.
        self._cameras = {cam.name: SharedMemoryCamera(cam.name, cam.model.intrinsics) for cam in spec.cameras}
        self._call_lock = threading.Lock()
        self._reply = threading.Event()
        self._answer: tuple[bool, Any] | None = None
        self._reader: threading.Thread | None = None
        self._gone: str | None = None  # why the child is no longer serving
        self._overlays: list[tuple[Any, str]] = []  # added before start: they go with the spec
        self.final_counters: dict[str, int] | None = None  # `counters()` once stopped, every frame delivered

    # ---- lifecycle ----------------------------------------------------------------------

    def start(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Start the child and wait until its bus, firmware and cameras run."""
        if self._process is not None:
            raise RuntimeError("the simulated hardware is already started")
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        writers: list[socket.socket] = []
        rings: dict[str, tuple[int, int]] = {}  # camera -> (ring fd, notice socket fd), as the child sees them
        for cam in self.spec.cameras:
            k = cam.model.intrinsics
            ring = FrameRing.create(cam.name, k.width, k.height)
            reader, writer = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            self._cameras[cam.name].attach(ring, reader)
            writers.append(writer)
            rings[cam.name] = (ring.fd, writer.fileno())
        self._gone = None
        self._stderr = tempfile.TemporaryFile(mode="w+b")
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-m", "drivers.sim.process", str(theirs.fileno())],
                pass_fds=[theirs.fileno(), *(fd for pair in rings.values() for fd in pair)],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=self._stderr,
            )
        finally:
            theirs.close()
            for writer in writers:
                writer.close()
        self._conn = Connection(ours.detach())
        self._conn.send((self.spec, self.channel, rings, self._overlays))
        if not self._conn.poll(timeout_s):
            self.stop()
            raise SimHardwareError(f"the simulated hardware did not start within {timeout_s:g} s{self._stderr_tail()}")
        try:
            ok, answer = self._conn.recv()
        except (EOFError, OSError):
            ok, answer = False, "it exited while starting"
        if not ok:
            self.stop()
            raise SimHardwareError(f"the simulated hardware failed to start: {answer}{self._stderr_tail()}")
        self._reader = threading.Thread(target=self._read, name="sim-hardware-link", daemon=True)
        self._reader.start()

    def stop(self) -> None:
        """Stop the child (it stops its cameras, expert, firmware and bus, in that order)."""
        process, self._process = self._process, None
        if process is not None:
            if self._conn is not None and self._gone is None:
                try:
                    self._conn.send(("stop", ()))
                except OSError:
                    pass
            try:
                process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        if self._conn is not None:
            self._conn.close()
        if self._reader is not None:
            self._reader.join(timeout=2.0)
            self._reader = None
        for camera in self._cameras.values():
            camera.stop()
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    def ended(self) -> str | None:
        """Why the hardware stopped serving while it should have (None while it serves)."""
        return self._gone

    def camera(self, name: str) -> SharedMemoryCamera:
        """The driver of camera `name` (frames from the child, once started)."""
        return camera_named(self._cameras, name)

    # ---- the world's truth and the injected faults ---------------------------------------

    def update(self) -> SceneState:
        """A consistent snapshot of the scene now."""
        return self._call("update")

    def project_object(self, name: str, model: CameraModel) -> tuple[float, float, float, float] | None:
        return self._call("project_object", name, model)

    def relayout(self, objects: Sequence[SceneObject], appearance: Appearance | None = None) -> None:
        self._call("relayout", tuple(objects), appearance)
        self.objects = {o.name: o for o in objects}

    def add_overlay(self, overlay: Any, *, layer: str = "top") -> None:
        """Paint `overlay` (picklable: it crosses to the renderers) into every view, from the
        first frame when added before `start`."""
        if self._process is None:
            self._overlays.append((overlay, layer))
        else:
            self._call("add_overlay", overlay, layer)

    def true_state(self) -> tuple[np.ndarray, float]:
        return self._call("true_state")

    def inject(self, kind: str, **params: Any) -> None:
        """A fault, now: one of the firmware's (`drivers.piper.sim.FAULT_KINDS`), or
        `leader_silence` (the scripted leader arm loses power)."""
        self._call("inject", kind, params)

    def counters(self) -> dict[str, int]:
        """Frames the bus carried, and what the firmware and the scripted expert sent and heard
        (while it runs: frames in flight may be counted by their sender only; see `final_counters`)."""
        return self._call("counters")

    def freeze(self, camera: str) -> None:
        """Camera `camera` stops delivering frames, as a stalled USB camera does."""
        self._call("freeze", camera)

    def clear_faults(self) -> None:
        """Undo every injected fault: the bus speaks and every camera streams again."""
        self._call("clear_faults")

    def demonstrate(self, target: str, place_at: tuple[float, float] | None = None) -> float:
        return self._call("demonstrate", target, place_at)

    def expert_busy(self) -> bool:
        return self._call("expert_busy")

    # ---- the control link -----------------------------------------------------------------

    def _call(self, method: str, *args: Any) -> Any:
        with self._call_lock:
            if self._gone is not None or self._conn is None:
                raise SimHardwareError(f"the simulated hardware is not running ({self._gone or 'not started'})")
            self._reply.clear()
            self._conn.send((method, args))
            if not self._reply.wait(CALL_TIMEOUT_S):
                raise SimHardwareError(f"the simulated hardware did not answer {method!r} within {CALL_TIMEOUT_S:g} s")
            assert self._answer is not None
            ok, value = self._answer
        if not ok:
            if isinstance(value, BaseException):
                raise value
            raise SimHardwareError(str(value))
        return value

    def _read(self) -> None:
        """Replies to calls and the scene's events (grasps, drops, successes), as they come."""
        assert self._conn is not None
        while True:
            try:
                message = self._conn.recv()
            except (EOFError, OSError):
                break
            if message[0] == "event":
                if self._on_event is not None:
                    self._on_event(message[1])
            elif message[0] == "stopped":
                self.final_counters = message[1]
            else:
                self._answer = message[1:]
                self._reply.set()
        process = self._process
        if process is not None:  # not asked to stop: it died
            try:
                code: int | None = process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                code = None
            self._gone = f"the simulated hardware process exited (code {code}){self._stderr_tail()}"
            self._answer = (False, self._gone)
            self._reply.set()

    def _stderr_tail(self) -> str:
        if self._stderr is None:
            return ""
        try:
            self._stderr.seek(0)
            text = self._stderr.read().decode("utf-8", "replace").strip()
        except (OSError, ValueError):
            return ""
        return f": {text[-STDERR_TAIL_CHARS:]}" if text else ""


# ---- the child ------------------------------------------------------------------------------


class ExportedCamera(SimCamera):
    """A simulated camera whose frames also go into a shared ring, announced to the app."""

    def __init__(self, scene: SimScene, spec: CameraSpec, ring: FrameRing, notices: socket.socket) -> None:
        super().__init__(spec.name, scene, spec.model, spec.fps)
        self.ring, self.notices = ring, notices

    def _publish(self, frame: Frame) -> None:
        announce(self.notices, self.ring.write(frame.seq, frame.stamp_ns, frame.rgb), frame.seq)
        super()._publish(frame)  # its own slot keeps the sequence numbers counting


def _serve(conn: Connection) -> None:
    """Build the cell from the spec the app sends, run it and answer calls until told to stop."""
    spec, channel, rings, overlays = conn.recv()
    send_lock = threading.Lock()

    def send(message: tuple) -> None:
        with send_lock:
            try:
                conn.send(message)
            except OSError:
                pass  # the app is gone: the main loop sees the end and stops

    hub = CanHub(channel, realtime_priority=spec.realtime_priority)
    cell = SimCell(spec.objects, table_height_m=spec.table_height_m, channel=channel, interface=INTERFACE,
                   on_event=lambda event: send(("event", event)), seed=spec.seed, q0=spec.q0,
                   fk_variant=spec.fk_variant, appearance=spec.appearance, realtime_priority=spec.realtime_priority)
    for overlay, layer in overlays:
        cell.scene.add_overlay(overlay, layer=layer)
    cameras = {}
    for cam in spec.cameras:
        ring_fd, notice_fd = rings[cam.name]
        k = cam.model.intrinsics
        cameras[cam.name] = ExportedCamera(cell.scene, cam, FrameRing(ring_fd, k.width, k.height),
                                           socket.socket(fileno=notice_fd))
    expert = None
    if spec.expert is not None:
        expert = SimExpert(channel, cell.scene, cell.firmware.true_state, interface=INTERFACE,
                           speed_percent=spec.expert.speed_percent, gripper_effort_nm=spec.expert.gripper_effort_nm,
                           fk_variant=spec.fk_variant, realtime_priority=spec.realtime_priority)
    started: list[Callable[[], None]] = []
    try:
        for begin, end in ((cell.start, cell.stop), *(((expert.start, expert.stop),) if expert else ()),
                           *((c.start, c.stop) for c in cameras.values())):
            begin()
            started.append(end)
    except Exception as exc:
        send((False, f"{type(exc).__name__}: {exc}"))
        raise
    send((True, None))

    def inject(kind: str, params: dict[str, Any]) -> None:
        if kind == LEADER_SILENCE:
            _expert(expert).stop()
        else:
            cell.firmware.inject(kind, **params)

    def clear_faults() -> None:
        cell.firmware.clear_faults()
        for camera in cameras.values():
            camera.unfreeze()

    def counters() -> dict[str, int]:
        return {"bus_frames": hub.frames, "firmware_sent": cell.firmware.frames_sent,
                "firmware_received": cell.firmware.frames_received,
                "expert_sent": 0 if expert is None else expert.frames_sent}

    calls: dict[str, Callable[..., Any]] = {
        "update": cell.scene.update,
        "project_object": cell.scene.project_object,
        "relayout": cell.scene.relayout,
        "add_overlay": lambda overlay, layer: cell.scene.add_overlay(overlay, layer=layer),
        "true_state": cell.firmware.true_state,
        "inject": inject,
        "freeze": lambda name: cameras[name].freeze(),
        "clear_faults": clear_faults,
        "counters": counters,
        "demonstrate": lambda target, place_at: _expert(expert).demonstrate(target, place_at),
        "expert_busy": lambda: _expert(expert).busy(),
    }
    asked_to_stop = False
    try:
        while True:
            try:
                method, args = conn.recv()
            except (EOFError, OSError):
                return  # the app is gone
            if method == "stop":
                asked_to_stop = True
                return
            try:
                reply = ("result", True, calls[method](*args))
            except Exception as exc:  # the app raises it as it was raised here
                reply = ("result", False, exc if _picklable(exc) else f"{type(exc).__name__}: {exc}")
            send(reply)
    finally:
        for end in reversed(started):
            end()
        hub.settle()
        if asked_to_stop:
            send(("stopped", counters()))
        hub.close()


def _expert(expert: Any) -> Any:
    if expert is None:
        raise SimHardwareError("this simulated cell has no scripted expert (it was started without a leader arm)")
    return expert


def _picklable(value: Any) -> bool:
    try:
        pickle.dumps(value)
    except Exception:
        return False
    return True


def main(argv: Sequence[str]) -> None:
    sys.setswitchinterval(CHILD_SWITCH_INTERVAL_S)
    conn = Connection(int(argv[0]))
    try:
        _serve(conn)
    finally:
        conn.close()
    os._exit(0)  # daemon threads (renderers mid-frame) must not delay the exit


if __name__ == "__main__":
    main(sys.argv[1:])
