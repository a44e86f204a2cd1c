"""Rerun logging shared by live runs and replay.

The viewer is a consumer behind a bounded queue: every `log_*` call is a deque append
that drops (and counts) when the queue is full, so the control loop, the camera readers
and the workers never wait on rerun (nor pay for waking its thread: it polls). All rerun work (JPEG encoding, overlays,
`set_time`, `log`) happens on the viewer's own thread, into a `RecordingStream` the viewer
owns, so two viewers (tests, a run and a replay) never share rerun's global state.

Everything is logged on one `time` timeline stamped with the message's own wall-clock
nanoseconds, never as static data, so a recording can be scrubbed back frame by frame.
`play` drives the same logging from a recording, so a replay looks like the live run.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

from gta_app.messages import (
    STATE_NAMES,
    ActionChunk,
    ArmState,
    Box,
    Event,
    Frame,
    Guidance,
    GuidanceEvent,
    JointCommand,
    Point,
    ReasoningState,
    Trace,
)
from gta_app.overlays import GUIDANCE_RGBA, MODEL_RGBA, OBJECT_RGBA, cot_in_pixels
from gta_app.policy.cot import CoT
from gta_app.recording import topics
from gta_app.recording.reader import Recording, Truncation
from gta_app.runtime.subscribers import Subscriber

log = logging.getLogger(__name__)

TIMELINE = "time"
PRIMARY = "primary"
WRIST = "wrist"
SINKS = "none, spawn, web, or a file path ending in .rrd"

# Entity paths (one place, so the blueprint, the tests and the replay agree).
COT_TEXT = "reasoning/cot"
REASONING_LOG = "log/reasoning"
EVENTS_LOG = "log/events"
GUIDANCE_LOG = "log/guidance"


def image_path(camera: str) -> str:
    return f"camera/{camera}/image"


def cot_overlay_path() -> str:
    return f"camera/{PRIMARY}/cot"


def guidance_overlay_path() -> str:
    return f"camera/{PRIMARY}/guidance"


def joint_path(joint: str, series: str) -> str:
    """`series` is measured, commanded or planned."""
    return f"joints/{joint}/{series}"




def _rgba8(rgba: tuple[float, float, float, float]) -> tuple[int, int, int, int]:
    return tuple(round(255 * c) for c in rgba)  # type: ignore[return-value]


# The same colours as the recording's annotations: the model's and the operator's never mix.
MODEL_COLOR = _rgba8(MODEL_RGBA)
OBJECT_COLOR = _rgba8(OBJECT_RGBA)
GUIDANCE_COLOR = _rgba8(GUIDANCE_RGBA)
SERIES_COLORS = {"measured": (80, 160, 255), "commanded": (255, 140, 0), "planned": (120, 220, 120)}
WARN_KINDS = frozenset({"watchdog", "fault", "drop"})
POLL_S = 0.01  # how often the viewer thread looks for new items: a view 10 ms late is not noticed
JOINT_BATCH_S = 0.1
STARTUP_GRACE_S = 1.0  # a rerun process still up this long after listening has started for good


class ViewerError(RuntimeError):
    """The requested viewer sink cannot be opened here; the message says why and what to use."""


def has_display() -> bool:
    """Whether a native viewer window can open (macOS and Windows always can)."""
    if sys.platform != "linux":
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def default_blueprint() -> rrb.Blueprint:
    """Primary view with overlays, wrist view, CoT text, joint plots and the logs."""
    joint_plots = rrb.Grid(
        *(rrb.TimeSeriesView(origin=f"joints/{name}", name=name) for name in STATE_NAMES),
        grid_columns=2,
        name="joints",
    )
    cameras = rrb.Vertical(
        rrb.Spatial2DView(origin=f"camera/{PRIMARY}", name="primary"),
        rrb.Spatial2DView(origin=f"camera/{WRIST}", name="wrist"),
        row_shares=[3, 2],
    )
    text = rrb.Horizontal(
        rrb.TextDocumentView(origin=COT_TEXT, name="chain of thought"),
        rrb.TextLogView(origin="log", name="events"),
    )
    return rrb.Blueprint(
        rrb.Horizontal(cameras, rrb.Vertical(text, joint_plots, row_shares=[2, 3]), column_shares=[2, 3]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="expanded"),  # the scrub bar
    )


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
        self._jpeg_params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]
        self._lossless = lossless
        self._dropped = 0
        self._failed = 0
        self._drop_lock = threading.Lock()
        self._queue_size = queue_size
        self._frame_queue_size = frame_queue_size
        self._items: collections.deque[tuple[Callable[[Any], None], Any]] | None = None
        self._frames: collections.deque[tuple[Callable[[Any], None], Any]] = collections.deque()
        self._stopping = threading.Event()
        self._server: subprocess.Popen[bytes] | None = None
        self._primary_size: tuple[int, int] | None = None
        self._joint_rows: dict[str, list[tuple[int, Sequence[float]]]] = {"measured": [], "commanded": []}
        self._joints_due: float | None = None
        self._guidance = Guidance()
        self._reported: set[str] = set()  # what already failed once, so a bad stream logs one error
        self._closed = False

        kind = _sink_kind(sink)
        if kind == "none":
            return
        recording = rr.RecordingStream(application_id, recording_id=recording_id)
        if not recording.is_enabled():
            log.info("RERUN=off: viewer sink %r disabled", sink)
            return
        recording.set_log_time_enabled(False)
        self._recording = recording
        self._open_sink(kind, sink, grpc_port, web_port)
        if recording_name is not None:
            recording.send_recording_name(recording_name)  # how the viewer lists it
        self._items = collections.deque()
        self._thread = threading.Thread(target=self._consume, name="viewer", daemon=True)
        self._thread.start()
        self._submit(self._draw_series_styles, None)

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
        self._submit(self._draw_frame, frame, image=True)

    def log_jpeg(self, camera: str, stamp_ns: int, jpeg: bytes) -> None:
        """An already JPEG-encoded image (a recorded one), logged as is."""
        self._submit(self._draw_jpeg, (camera, stamp_ns, jpeg), image=True)

    def log_reasoning(self, state: ReasoningState) -> None:
        """The CoT text, and its objects, pick, place, affordance and path over the primary image."""
        self._submit(self._draw_reasoning, state)

    def log_guidance(self, guidance: Guidance, stamp_ns: int) -> None:
        """Replace the operator's active guidance, drawn over the primary image in its own colour."""
        self._submit(self._draw_guidance, (guidance, stamp_ns))

    def log_guidance_event(self, event: GuidanceEvent) -> None:
        """One operator line and what became of it, in the guidance log; a line that changed
        the guidance (or up-front flags) also redraws the guidance overlay."""
        self._submit(self._draw_guidance_event, event)

    def log_state(self, state: ArmState) -> None:
        """Measured joints and gripper, one plot per joint."""
        self._submit(self._draw_state, state)

    def log_command(self, command: JointCommand) -> None:
        """Commanded joints and gripper, on the same plots as the measured ones."""
        self._submit(self._draw_command, command)

    def log_chunk(self, chunk: ActionChunk) -> None:
        """The planned trajectory of a chunk, each action at the time it is due."""
        self._submit(self._draw_chunk, chunk)

    def log_event(self, event: Event) -> None:
        """An episode event; watchdogs, faults and drops are warnings."""
        self._submit(self._draw_event, event)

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
            self._server.terminate()
            try:
                self._server.wait(timeout)
            except subprocess.TimeoutExpired:
                self._server.kill()
                self._server.wait()
        if self._dropped:
            log.warning("viewer dropped %d log calls (queue full)", self._dropped)

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _submit(self, draw: Callable[[Any], None], payload: Any, *, image: bool = False) -> None:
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

    # ---- sinks ----

    def _open_sink(self, kind: str, sink: str, grpc_port: int, web_port: int) -> None:
        blueprint = default_blueprint()
        if kind == "rrd":
            path = Path(sink)
            if not path.parent.is_dir():
                raise ViewerError(f"cannot write {sink}: folder {path.parent} does not exist")
            self._recording.save(path, default_blueprint=blueprint)
        elif kind == "spawn":
            if not has_display():
                raise ViewerError(
                    "viewer 'spawn' needs a display (DISPLAY / WAYLAND_DISPLAY is not set); "
                    "use --viewer web or --viewer PATH.rrd instead"
                )
            if not _port_in_use(grpc_port):  # a viewer already open there is reused, as rr.spawn does
                _start_rerun(["--port", str(grpc_port), "--hide-welcome-screen"], (grpc_port,), "viewer", detach=True)
            self._recording.connect_grpc(f"rerun+http://127.0.0.1:{grpc_port}/proxy", default_blueprint=blueprint)
        else:
            for port in (grpc_port, web_port):
                if _port_in_use(port):
                    raise ViewerError(f"viewer 'web': port {port} on 127.0.0.1 is in use; pick other ports")
            self._server = _start_rerun(
                ["--serve-web", "--port", str(grpc_port), "--web-viewer-port", str(web_port)],
                (grpc_port, web_port),
                "web server",
            )
            grpc_url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
            self._recording.connect_grpc(grpc_url, default_blueprint=blueprint)
            self.url = f"http://127.0.0.1:{web_port}/?url={quote(grpc_url, safe='')}"
            print(f"rerun web viewer: {self.url}", flush=True)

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
                    self._run(self._send_joints, None)
                    return
                self._stopping.wait(POLL_S)
            if self._joints_due is not None and time.monotonic() >= self._joints_due:
                self._run(self._send_joints, None)

    def _mark(self, logged: threading.Event) -> None:
        """Reached by the viewer thread once everything queued before a `flush` is logged."""
        while self._frames:
            self._run(*self._frames.popleft())
        self._send_joints(None)
        logged.set()

    def _run(self, draw: Callable[[Any], None], payload: Any) -> None:
        try:
            draw(payload)
        except Exception:
            self._failed += 1
            if draw.__name__ not in self._reported:
                self._reported.add(draw.__name__)
                log.exception("viewer could not log %s", draw.__name__.removeprefix("_draw_"))

    def _at(self, stamp_ns: int) -> None:
        self._recording.set_time(TIMELINE, timestamp=np.datetime64(int(stamp_ns), "ns"))

    def _draw_series_styles(self, _: None) -> None:
        for name in STATE_NAMES:
            for series, color in SERIES_COLORS.items():
                style = (
                    rr.SeriesPoints(colors=[color], names=[series], marker_sizes=[1.5])
                    if series == "planned"
                    else rr.SeriesLines(colors=[color], names=[series])
                )
                self._recording.log(joint_path(name, series), style, static=True)

    def _draw_frame(self, frame: Frame) -> None:
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR), self._jpeg_params)
        if not ok:
            raise ValueError(f"JPEG encoding failed for a {frame.rgb.shape} frame from {frame.camera}")
        if frame.camera == PRIMARY:
            self._primary_size = (frame.rgb.shape[1], frame.rgb.shape[0])
        self._log_image(frame.camera, frame.stamp_ns, jpeg.tobytes())

    def _draw_jpeg(self, item: tuple[str, int, bytes]) -> None:
        camera, stamp_ns, jpeg = item
        if camera == PRIMARY and self._primary_size is None:
            # Overlays need the image size; decode the first primary image once to learn it.
            image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
            if image is None:
                raise ValueError(f"cannot decode the {len(jpeg)}-byte JPEG from {camera}")
            self._primary_size = (image.shape[1], image.shape[0])
        self._log_image(camera, stamp_ns, jpeg)

    def _log_image(self, camera: str, stamp_ns: int, jpeg: bytes) -> None:
        self._at(stamp_ns)
        self._recording.log(image_path(camera), rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))

    def _draw_reasoning(self, state: ReasoningState) -> None:
        self._at(state.source_stamp_ns)
        self._recording.log(COT_TEXT, rr.TextDocument(cot_markdown(state), media_type="text/markdown"))
        timings = ", ".join(f"{k} {v:.0f}" for k, v in state.timings.items())
        summary = f"v{state.version} epoch {state.epoch}: {state.instruction}" + (f" ({timings})" if timings else "")
        self._recording.log(REASONING_LOG, rr.TextLog(summary, level=rr.TextLogLevel.INFO))
        root = cot_overlay_path()
        if state.cot is None or self._primary_size is None:
            # Pixels need the primary image size; without a frame yet, nothing would land right.
            self._recording.log(root, rr.Clear(recursive=True))
            return
        objects, layer = cot_in_pixels(state.cot, self._primary_size)
        self._log_or_clear(
            f"{root}/objects",
            objects
            and rr.Boxes2D(
                array=[[b.x1, b.y1, b.x2, b.y2] for b in objects],
                array_format=rr.Box2DFormat.XYXY,
                labels=[b.phrase or "" for b in objects],
                colors=[OBJECT_COLOR],
            ),
        )
        self._draw_spatial(root, MODEL_COLOR, layer)

    def _draw_guidance(self, item: tuple[Guidance, int]) -> None:
        self._guidance, stamp_ns = item
        self._at(stamp_ns)
        self._draw_spatial(guidance_overlay_path(), GUIDANCE_COLOR, self._guidance)

    def _draw_spatial(self, root: str, color: tuple[int, ...], layer: Guidance) -> None:
        """Pick and place boxes, an affordance point and a path; whatever is absent is cleared."""
        point, trace = layer.point, layer.trace
        self._log_or_clear(f"{root}/pick", layer.pick and _box(layer.pick, "pick", color))
        self._log_or_clear(f"{root}/place", layer.place and _box(layer.place, "place", color))
        self._log_or_clear(
            f"{root}/point",
            point
            and rr.Points2D([[point.x, point.y]], labels=[point.phrase or "point"], colors=[color], radii=[6.0]),
        )
        self._log_or_clear(
            f"{root}/path",
            trace and rr.LineStrips2D([list(trace.points)], colors=[color], radii=[2.0], labels=["path"]),
        )

    def _log_or_clear(self, path: str, archetype: Any) -> None:
        self._recording.log(path, archetype if archetype else rr.Clear(recursive=False))

    def _draw_guidance_event(self, event: GuidanceEvent) -> None:
        self._at(event.stamp_ns)
        if event.applied:
            text, level = f"> {event.line}", rr.TextLogLevel.INFO
        else:
            text, level = f"> {event.line}: {event.error or 'not applied'}", rr.TextLogLevel.WARN
        self._recording.log(GUIDANCE_LOG, rr.TextLog(text, level=level, color=GUIDANCE_COLOR))
        changed = guidance_after(event, self._guidance)
        if changed is not self._guidance:
            self._draw_guidance((changed, event.stamp_ns))

    def _draw_state(self, state: ArmState) -> None:
        self._buffer_joints("measured", state.stamp_ns, (*state.q, state.gripper_m))

    def _draw_command(self, command: JointCommand) -> None:
        self._buffer_joints("commanded", command.stamp_ns, (*command.q, command.gripper_m))

    def _buffer_joints(self, series: str, stamp_ns: int, values: Sequence[float]) -> None:
        """Joint samples arrive at the control rate; they go out as columns every JOINT_BATCH_S
        (14 `send_columns` per batch instead of 14 `log` calls per sample)."""
        if len(values) != len(STATE_NAMES):
            raise ValueError(f"expected {len(STATE_NAMES)} joint and gripper values, got {len(values)}")
        self._joint_rows[series].append((int(stamp_ns), values))
        if self._joints_due is None:
            self._joints_due = time.monotonic() + JOINT_BATCH_S

    def _send_joints(self, _: None) -> None:
        self._joints_due = None
        for series, rows in self._joint_rows.items():
            if not rows:
                continue
            self._joint_rows[series] = []
            times = [rr.TimeColumn(TIMELINE, timestamp=np.array([stamp for stamp, _ in rows], dtype="datetime64[ns]"))]
            values = np.array([v for _, v in rows], dtype=np.float64)
            for j, name in enumerate(STATE_NAMES):
                self._recording.send_columns(
                    joint_path(name, series), indexes=times, columns=rr.Scalars.columns(scalars=values[:, j])
                )

    def _draw_chunk(self, chunk: ActionChunk) -> None:
        due = np.array([chunk.due_ns(k) for k in range(len(chunk.actions))], dtype="datetime64[ns]")
        times = [rr.TimeColumn(TIMELINE, timestamp=due)]
        for i, name in enumerate(STATE_NAMES):
            self._recording.send_columns(
                joint_path(name, "planned"), indexes=times, columns=rr.Scalars.columns(scalars=chunk.actions[:, i])
            )

    def _draw_event(self, event: Event) -> None:
        self._at(event.stamp_ns)
        level = rr.TextLogLevel.WARN if event.kind in WARN_KINDS else rr.TextLogLevel.INFO
        self._recording.log(EVENTS_LOG, rr.TextLog(f"{event.kind}: {event.message}", level=level))


# ---- replay: a recording's messages back through the same logging as a live run ----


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


@dataclass(frozen=True, slots=True)
class PlaybackReport:
    """What `play` sent to the viewer, and why it stopped early if it did."""

    per_topic: Mapping[str, int]
    truncation: Truncation | None  # the recording had no footer (writer killed)
    stopped: str | None  # reading failed part-way: what was played is everything before it
    wall_s: float

    @property
    def messages(self) -> int:
        return sum(self.per_topic.values())


def play(
    recording: Recording,
    viewer: Viewer,
    *,
    speed: float = 1.0,
    sleep: Callable[[float], None] = time.sleep,
    clock: Callable[[], float] = time.monotonic,
) -> PlaybackReport:
    """Log every image, state, command, reasoning (with its CoT overlays), chunk, guidance
    line (its overlay rebuilt line by line, as the console applied them) and event of
    `recording` at its recorded pace divided by `speed` (0: no waiting).
    """
    if speed < 0 or not math.isfinite(speed):
        raise ValueError(f"speed must be a finite number >= 0 (0 = as fast as possible), got {speed}")
    cameras = {topics.image_topic(name): name for name in topics.CAMERAS}
    wanted = [*cameras, topics.ROBOT_STATE, topics.ROBOT_COMMAND, topics.REASONING, topics.CHUNK,
              topics.GUIDANCE, topics.EVENTS]  # fmt: skip
    per_topic: dict[str, int] = {}
    stopped = None
    started = clock()
    first_ns: int | None = None
    messages = recording.messages(wanted, decode=False)
    while True:
        try:
            message = next(messages, None)
        except Exception as exc:  # damage past the readable prefix: keep what was played
            stopped = f"{type(exc).__name__}: {exc}"
            break
        if message is None:
            break
        if speed > 0:
            first_ns = message.log_time_ns if first_ns is None else first_ns
            delay = started + (message.log_time_ns - first_ns) / 1e9 / speed - clock()
            if delay > 0:
                sleep(delay)
        topic, data, stamp = message.topic, message.data, message.log_time_ns
        if topic in cameras:
            image = CompressedImage.FromString(data)
            if image.format == "jpeg":
                viewer.log_jpeg(cameras[topic], stamp, image.data)
            else:
                viewer.log_frame(topics.decode_frame(image, cameras[topic], message.sequence, stamp_ns=stamp))
        elif topic == topics.ROBOT_STATE:
            viewer.log_state(topics.arm_state_from_message(JointStates.FromString(data)))
        elif topic == topics.ROBOT_COMMAND:
            viewer.log_command(topics.command_from_message(JointStates.FromString(data)))
        elif topic == topics.REASONING:
            viewer.log_reasoning(reasoning_from_json(data))
        elif topic == topics.CHUNK:
            viewer.log_chunk(topics.chunk_from_json(data))
        elif topic == topics.GUIDANCE:
            viewer.log_guidance_event(topics.guidance_from_json(data, stamp))
        else:
            viewer.log_event(topics.event_from_json(data, stamp))
        per_topic[topic] = per_topic.get(topic, 0) + 1
    return PlaybackReport(per_topic, recording.truncation, stopped, clock() - started)


def reasoning_from_json(data: bytes) -> ReasoningState:
    """A recorded reasoning (features are not recorded)."""
    value = topics.load_json(data)
    return ReasoningState(
        version=value["version"],
        epoch=value["epoch"],
        source_stamp_ns=value["source_stamp_ns"],
        instruction=value["instruction"],
        cot_text=value["cot_text"],
        cot=None if value["cot"] is None else cot_from_json(value["cot"]),
        features=None,
        timings=value["timings"],
    )


def cot_from_json(value: Mapping[str, Any]) -> CoT:
    """Back from the recorded `dataclasses.asdict` form, where tuples became lists."""

    def pair(item: Sequence[Any] | None) -> Any:
        return None if item is None else tuple(item)

    pick = value.get("pick")
    return CoT(
        task=value.get("task"),
        subtasks=tuple(value.get("subtasks", ())),
        current=value.get("current"),
        objects=tuple((name, tuple(box)) for name, box in value.get("objects", ())),
        pick=None if pick is None else (pick[0], tuple(pick[1])),
        place=pair(value.get("place")),
        affordance=pair(value.get("affordance")),
        gripper_path=tuple(tuple(p) for p in value.get("gripper_path", ())),
        problems=tuple(value.get("problems", ())),
    )


def guidance_after(event: GuidanceEvent, guidance: Guidance) -> Guidance:
    """The active guidance after one operator line: `guidance` itself unless the line applied
    a change. `parsed` is a console command (`guidance.describe`) or, for up-front flags, the
    whole guidance (`dataclasses.asdict`)."""
    parsed = event.parsed or {}
    if not event.applied or not parsed:
        return guidance
    command = parsed.get("command")
    if command is None:
        return guidance_from_json(parsed)
    if command == "clear":
        return Guidance()
    if command == "point":
        x, y = parsed["point"]
        return dataclasses.replace(guidance, point=Point(x, y, parsed.get("phrase")))
    if command == "trace":
        return dataclasses.replace(guidance, trace=Trace(tuple((x, y) for x, y in parsed["points"])))
    if command in ("pick", "place"):
        return dataclasses.replace(guidance, **{command: Box(*parsed["box"], phrase=parsed.get("phrase"))})
    return guidance


def guidance_from_json(value: Mapping[str, Any]) -> Guidance:
    """Back from the `dataclasses.asdict` form of a Guidance."""
    point, pick, place, trace = (value.get(k) for k in ("point", "pick", "place", "trace"))
    return Guidance(
        point=None if point is None else Point(**point),
        pick=None if pick is None else Box(**pick),
        place=None if place is None else Box(**place),
        trace=None if trace is None else Trace(tuple((x, y) for x, y in trace["points"])),
    )


def _sink_kind(sink: str) -> str:
    if sink in ("none", "spawn", "web"):
        return sink
    if sink.endswith(".rrd"):
        return "rrd"
    raise ViewerError(f"unknown viewer sink {sink!r}: use {SINKS}")


def _box(box: Box, role: str, color: tuple[int, ...]) -> rr.Boxes2D:
    label = f"{role}: {box.phrase}" if box.phrase else role
    return rr.Boxes2D(
        array=[[box.x1, box.y1, box.x2, box.y2]], array_format=rr.Box2DFormat.XYXY, labels=[label], colors=[color]
    )


def cot_markdown(state: ReasoningState) -> str:
    """The readable parts of a CoT first, then the exact text the model wrote."""
    cot = state.cot
    lines = [f"**instruction** {state.instruction}", ""]
    if cot is not None:
        if cot.task:
            lines.append(f"**task** {cot.task}  ")
        if cot.subtasks:
            lines.append(f"**subtasks** {' → '.join(cot.subtasks)}  ")
        if cot.current:
            lines.append(f"**current** {cot.current}  ")
        if cot.problems:
            lines += ["", "**could not read**", *(f"- {problem}" for problem in cot.problems)]
    return "\n".join([*lines, "", "```", state.cot_text, "```"])


def _rerun_executable() -> str:
    """The rerun CLI shipped with rerun-sdk (found even when the venv is not on PATH)."""
    import rerun_cli

    bundled = Path(rerun_cli.__file__).parent / "rerun"
    if bundled.is_file():
        return str(bundled)
    found = shutil.which("rerun")
    if found is None:
        raise ViewerError("the rerun viewer executable (from rerun-sdk) is not installed")
    return found


def _start_rerun(
    args: list[str], ports: tuple[int, ...], what: str, *, detach: bool = False, startup_s: float = 15.0
) -> subprocess.Popen[bytes]:
    """Start the rerun CLI bound to 127.0.0.1 only (the SDK's own spawn and web viewer bind
    every interface) and wait until it listens on `ports` and stays up.

    A detached viewer window outlives the app, so an episode can be looked at afterwards.
    """
    # Its log goes to a file: an unread pipe would fill up and stall it.
    errors = tempfile.TemporaryFile()
    process = subprocess.Popen(
        [_rerun_executable(), "--bind", "127.0.0.1", *args],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=errors, env=_quiet_env(),
        start_new_session=detach,
    )  # fmt: skip

    def exited() -> ViewerError:
        errors.seek(0)
        lines = re.sub(r"\x1b\[[0-9;]*m", "", errors.read().decode(errors="replace")).strip().splitlines()
        return ViewerError(f"rerun {what} exited with code {process.returncode}: {lines[-1] if lines else 'no output'}")

    deadline = time.monotonic() + startup_s
    while not all(_port_in_use(port) for port in ports):
        if process.poll() is not None:
            raise exited()
        if time.monotonic() > deadline:
            process.kill()
            process.wait()
            raise ViewerError(f"rerun {what} did not listen on port(s) {ports} within {startup_s:.0f} s")
        time.sleep(0.05)
    try:
        # The native viewer listens before it opens its window; a display it cannot use ends it here.
        process.wait(STARTUP_GRACE_S)
    except subprocess.TimeoutExpired:
        return process
    raise exited()


def _port_in_use(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.settimeout(0.2)
        return probe.connect_ex(("127.0.0.1", port)) == 0


def _quiet_env() -> dict[str, str]:
    return {**os.environ, "RERUN_APP_ONLY": "true", "RUST_LOG": "warn"}
