"""The viewer the session and `replay` feed: bounded queues in front of a thread of its own.

Every `log_*` call is a deque append that drops (and counts) when the queue is full, so the
control loop, the camera readers and the workers never wait on rerun (nor pay for waking
its thread: it polls). All rerun work (JPEG encoding, overlays, `set_time`, `log`: the
`drawing.Drawing`) happens on the viewer's own thread, into a `RecordingStream` the viewer
owns, so two viewers (tests, a run and a replay) never share rerun's global state.
"""

from __future__ import annotations

import collections
import logging
import subprocess
import threading
import time
from collections.abc import Callable
from typing import Any

import rerun as rr

from gta_app.viewer.drawing import Drawing
from gta_app.viewer.process import open_sink, sink_kind, stop_server
from gta_core.messages import ActionChunk, ArmState, Event, Frame, Guidance, GuidanceEvent, JointCommand, ReasoningState
from gta_core.subscribers import Subscriber

log = logging.getLogger(__name__)

POLL_S = 0.01  # how often the viewer thread looks for new items: a view 10 ms late is not noticed

Draw = Callable[[Drawing, Any], None]
"""A queued item's work: a `Drawing` method (or the flush mark), run on the viewer thread."""


class Viewer:
    """Non-blocking rerun logging of one episode (or one replay) to one sink.

    `sink` is `none` (no thread, no rerun stream: every call returns at once), `spawn`
    (a native viewer window; needs a display), `web` (a rerun gRPC server and web viewer,
    both bound to 127.0.0.1; the URL is printed and kept in `url`) or a path ending in
    `.rrd`. `RERUN=off` in the environment turns any sink into `none`.

    Images queue apart from everything else (`frame_queue_size`, default about half a
    second of two 30 FPS cameras), since raw frames are large: a stalled sink costs at most
    that much memory. `lossless=True` makes full-queue calls wait instead of dropping; it is
    meant for offline producers such as replay, never for a live run.
    """

    def __init__(
        self,
        sink: str,
        *,
        application_id: str = "gta-app",
        recording_id: str | None = None,
        recording_name: str | None = None,
        queue_size: int = 512,
        frame_queue_size: int = 30,
        jpeg_quality: int = 80,
        lossless: bool = False,
        grpc_port: int = 9876,
        web_port: int = 9090,
    ) -> None:
        if queue_size < 1 or frame_queue_size < 1:
            raise ValueError(f"queue sizes must be at least 1, got {queue_size} and {frame_queue_size}")
        if not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {jpeg_quality}")
        self.sink = sink
        self.url: str | None = None
        self._lossless = lossless
        self._dropped = 0
        self._failed = 0
        self._drop_lock = threading.Lock()
        self._queue_size = queue_size
        self._frame_queue_size = frame_queue_size
        self._items: collections.deque[tuple[Draw, Any]] | None = None
        self._frames: collections.deque[tuple[Draw, Any]] = collections.deque()
        self._stopping = threading.Event()
        self._server: subprocess.Popen[bytes] | None = None
        self._reported: set[str] = set()  # what already failed once, so a bad stream logs one error
        self._closed = False

        kind = sink_kind(sink)
        if kind == "none":
            return
        recording = rr.RecordingStream(application_id, recording_id=recording_id)
        if not recording.is_enabled():
            log.info("RERUN=off: viewer sink %r disabled", sink)
            return
        recording.set_log_time_enabled(False)
        self._recording = recording
        opened = open_sink(recording, kind, sink, grpc_port, web_port)
        self._server, self.url = opened.server, opened.url
        self._drawing = Drawing(recording, jpeg_quality)
        if recording_name is not None:
            recording.send_recording_name(recording_name)  # how the viewer lists it
        self._items = collections.deque()
        self._thread = threading.Thread(target=self._consume, name="viewer", daemon=True)
        self._thread.start()
        self._submit(Drawing.series_styles, None)

    # ---- producer side: called from any thread, never blocks (unless lossless) ----

    @property
    def enabled(self) -> bool:
        """False for sink `none` or `RERUN=off`: callers may skip building what they would log."""
        return self._items is not None

    @property
    def dropped(self) -> int:
        """How many log calls were dropped because the queue was full."""
        return self._dropped

    @property
    def failed(self) -> int:
        """How many queued items raised while being logged (each is also logged once as an error)."""
        return self._failed

    def log_frame(self, frame: Frame) -> None:
        """A camera image under `camera/<name>/image`, JPEG-encoded on the viewer thread."""
        self._submit(Drawing.frame, frame, image=True)

    def log_jpeg(self, camera: str, stamp_ns: int, jpeg: bytes) -> None:
        """An already JPEG-encoded image (a recorded one), logged as is."""
        self._submit(Drawing.jpeg, (camera, stamp_ns, jpeg), image=True)

    def log_reasoning(self, state: ReasoningState) -> None:
        """The CoT text, and its objects, pick, place, affordance and path over the primary image."""
        self._submit(Drawing.reasoning, state)

    def log_guidance(self, guidance: Guidance, stamp_ns: int) -> None:
        """Replace the operator's active guidance, drawn over the primary image in its own colour."""
        self._submit(Drawing.guidance, (guidance, stamp_ns))

    def log_guidance_event(self, event: GuidanceEvent) -> None:
        """One operator line and what became of it, in the guidance log; a line that changed
        the guidance (or up-front flags) also redraws the guidance overlay."""
        self._submit(Drawing.guidance_event, event)

    def log_state(self, state: ArmState) -> None:
        """Measured joints and gripper, one plot per joint."""
        self._submit(Drawing.state, state)

    def log_command(self, command: JointCommand) -> None:
        """Commanded joints and gripper, on the same plots as the measured ones."""
        self._submit(Drawing.command, command)

    def log_chunk(self, chunk: ActionChunk) -> None:
        """The planned trajectory of a chunk, each action at the time it is due."""
        self._submit(Drawing.chunk, chunk)

    def log_event(self, event: Event) -> None:
        """An episode event; watchdogs, faults and drops are warnings."""
        self._submit(Drawing.event, event)

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until everything queued so far is logged and handed to the sink; False on timeout."""
        if self._items is None or self._closed:
            return True
        deadline = None if timeout is None else time.monotonic() + timeout
        logged = threading.Event()
        self._items.append((self._mark, logged))  # past the bound: flushing is not a live-path call
        if not logged.wait(timeout):
            return False
        self._recording.flush(timeout_sec=1e38 if deadline is None else max(0.0, deadline - time.monotonic()))
        return True

    def close(self, timeout: float = 10.0) -> None:
        """Log what is queued, finish the sink (an .rrd gets its footer) and stop the thread."""
        if self._closed:
            return
        self._closed = True
        if self._items is None:
            return
        self._stopping.set()
        self._thread.join(timeout)
        if self._thread.is_alive():
            unlogged = len(self._items) + len(self._frames)
            log.error("viewer thread stalled; closing with %d items unlogged", unlogged)
        try:
            self._recording.flush(timeout_sec=timeout)
        except Exception as exc:  # a stalled gRPC peer must not keep the app from shutting down
            log.error("viewer flush failed: %s", exc)
        self._recording.disconnect()
        if self._server is not None:
            stop_server(self._server, timeout)
        if self._dropped:
            log.warning("viewer dropped %d log calls (queue full)", self._dropped)

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _submit(self, draw: Draw, payload: Any, *, image: bool = False) -> None:
        # A deque append under the GIL: no lock, no wake-up of the viewer thread (it polls).
        if self._items is None or self._closed:
            return
        items, limit = (self._frames, self._frame_queue_size) if image else (self._items, self._queue_size)
        if self._lossless:
            while len(items) >= limit and self._thread.is_alive():
                time.sleep(POLL_S / 10)
        elif len(items) >= limit:
            with self._drop_lock:
                self._dropped += 1
            return
        items.append((draw, payload))

    # ---- consumer side: the viewer thread only ----

    def _consume(self) -> None:
        assert self._items is not None
        items, frames = self._items, self._frames
        while True:
            busy = bool(frames or items)
            if frames:
                self._run(*frames.popleft())
            if items:
                self._run(*items.popleft())
            if not busy:
                if self._stopping.is_set():
                    self._run(Drawing.send_joints, None)
                    return
                self._stopping.wait(POLL_S)
            due = self._drawing.joints_due
            if due is not None and time.monotonic() >= due:
                self._run(Drawing.send_joints, None)

    def _mark(self, drawing: Drawing, logged: threading.Event) -> None:
        """Reached by the viewer thread once everything queued before a `flush` is logged."""
        while self._frames:
            self._run(*self._frames.popleft())
        drawing.send_joints(None)
        logged.set()

    def _run(self, draw: Draw, payload: Any) -> None:
        try:
            draw(self._drawing, payload)
        except Exception:
            self._failed += 1
            if draw.__name__ not in self._reported:
                self._reported.add(draw.__name__)
                log.exception("viewer could not log %s", draw.__name__)


class ViewerSubscriber(Subscriber):
    """A live session's messages into a `Viewer` (everything but the raw CAN frames)."""

    def __init__(self, viewer: Viewer) -> None:
        self._viewer = viewer

    def on_frame(self, frame: Frame) -> None:
        self._viewer.log_frame(frame)

    def on_state(self, state: ArmState) -> None:
        self._viewer.log_state(state)

    def on_command(self, command: JointCommand) -> None:
        self._viewer.log_command(command)

    def on_reasoning(self, state: ReasoningState) -> None:
        self._viewer.log_reasoning(state)

    def on_chunk(self, chunk: ActionChunk) -> None:
        self._viewer.log_chunk(chunk)

    def on_guidance(self, event: GuidanceEvent) -> None:
        self._viewer.log_guidance_event(event)

    def on_event(self, event: Event) -> None:
        self._viewer.log_event(event)
