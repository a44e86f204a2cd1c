"""The operator console: one command per line on stdin, answers on stdout.

It is plain line-based text, so it works over SSH and when stdin is a pipe or a pty (no key
grabbing, no raw mode). Reading happens on its own thread through `select` on the file
descriptor, so `stop()` never waits on a blocked read; end of input (a closed pipe,
/dev/null, Ctrl-D) ends the console and never the episode. All output goes through one
writer thread, so a slow terminal can never stall the thread that reported something.

Every line is answered on its own line: accepted guidance or task changes bump the epoch
and echo the exact instruction the reasoner will be sent; a bad line gets one specific
error and changes nothing. The status line is printed on `status` and whenever the
subtask, the guidance or the hold/fault state changes, never mid-line.
"""

from __future__ import annotations

import codecs
import os
import queue
import select
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import IO

from gta_app.clock import wall_ns
from gta_app.guidance import (
    HELP_TEXT,
    ClearGuidance,
    GuidanceError,
    Help,
    Hold,
    NewTask,
    Quit,
    Resume,
    SetPick,
    SetPlace,
    SetPoint,
    SetTrace,
    apply,
    describe,
    parse_line,
)
from gta_app.messages import Event, Guidance, GuidanceEvent, ReasoningState
from gta_app.policy.prompt import build_instruction
from gta_app.runtime.control import ControlStats
from gta_app.runtime.slots import Directive, DirectiveHolder, ReasoningCache
from gta_app.runtime.workers import WorkerStats

STATUS_HELP = "status                     rates, subtask, guidance, holds and faults"
POLL_S = 0.2


def _n(value: float) -> str:
    return f"{value:g}"


def describe_guidance(guidance: Guidance) -> str:
    """Short human form of the active guidance, in pixels."""
    parts = []
    if guidance.point is not None:
        p = guidance.point
        parts.append(f"point ({_n(p.x)},{_n(p.y)})" + (f" {p.phrase!r}" if p.phrase else ""))
    for name, box in (("pick", guidance.pick), ("place", guidance.place)):
        if box is not None:
            corners = ",".join(_n(v) for v in (box.x1, box.y1, box.x2, box.y2))
            parts.append(f"{name} [{corners}]" + (f" {box.phrase!r}" if box.phrase else ""))
    if guidance.trace is not None:
        parts.append(f"trace of {len(guidance.trace.points)} points")
    return "; ".join(parts) or "none"


@dataclass(frozen=True)
class Status:
    """What the operator needs at a glance."""

    epoch: int
    task: str
    guidance: str
    subtask: str | None
    reasoner: WorkerStats | None
    actor: WorkerStats | None
    holding: bool
    hold_reasons: tuple[str, ...]
    faults: tuple[str, ...]
    chunk_version: int | None = None  # reasoning version of the chunk being executed

    def key(self) -> tuple[object, ...]:
        """The part whose change is worth a line of its own (not the ever-moving rates)."""
        return (self.epoch, self.subtask, self.guidance, self.holding, self.hold_reasons, self.faults,
                self.chunk_version is None)

    def line(self) -> str:
        def rate(stats: WorkerStats | None) -> str:
            if stats is None:
                return "-"
            state = "" if stats.alive else " (stopped)"
            return f"{stats.rate_hz:.1f} Hz {stats.latency_ms:.0f} ms{state}"

        if self.holding:
            hold = "HOLD: " + "; ".join(self.hold_reasons)
        elif self.chunk_version is None:
            hold = "holding pose: no chunk to execute"
        else:
            hold = f"executing chunk of reasoning v{self.chunk_version}"
        text = (
            f"[status] epoch {self.epoch} | reasoner {rate(self.reasoner)} | actor {rate(self.actor)} | "
            f"subtask {self.subtask or '-'} | guidance {self.guidance} | {hold}"
        )
        if self.faults:
            text += " | faults: " + "; ".join(self.faults)
        return text


def collect_status(
    directives: DirectiveHolder,
    cache: ReasoningCache | None = None,
    control: Callable[[], ControlStats] | None = None,
    reasoner: Callable[[], WorkerStats] | None = None,
    actor: Callable[[], WorkerStats] | None = None,
) -> Status:
    """Gather a Status from the live parts (any may be missing)."""
    directive = directives.current()
    reasoning: ReasoningState | None = cache.latest() if cache is not None else None
    cot = reasoning.cot if reasoning is not None else None
    reasoner_stats = reasoner() if reasoner is not None else None
    actor_stats = actor() if actor is not None else None
    control_stats = control() if control is not None else None
    return Status(
        epoch=directive.epoch,
        task=directive.task,
        guidance=describe_guidance(directive.guidance),
        subtask=getattr(cot, "current", None),
        reasoner=reasoner_stats,
        actor=actor_stats,
        holding=control_stats.holding if control_stats is not None else False,
        hold_reasons=control_stats.hold_reasons if control_stats is not None else (),
        faults=tuple(f"{w.name}: {w.error}" for w in (reasoner_stats, actor_stats) if w is not None and w.error),
        chunk_version=None
        if control_stats is None or control_stats.active_chunk is None
        else control_stats.active_chunk.reasoning_version,
    )


class Console:
    """Reads operator lines from `input_stream` and applies them; see the module docstring."""

    def __init__(
        self,
        input_stream: IO[str] | IO[bytes],
        output_stream: IO[str],
        directives: DirectiveHolder,
        *,
        image_size: tuple[int, int],
        on_guidance_event: Callable[[GuidanceEvent], None] | None = None,
        on_hold: Callable[[str], None] | None = None,
        on_resume: Callable[[], bool] | None = None,
        on_quit: Callable[[], None] | None = None,
        status: Callable[[], Status] | None = None,
        status_check_s: float = 1.0,
    ) -> None:
        self._input = input_stream
        self._output = output_stream
        self._directives = directives
        self.image_size = image_size
        self._on_guidance_event = on_guidance_event
        self._on_hold = on_hold
        self._on_resume = on_resume
        self._on_quit = on_quit
        self._status = status
        self._status_check_s = status_check_s
        self._lines: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._reader: threading.Thread | None = None
        self._writer: threading.Thread | None = None
        self._status_key: tuple[object, ...] | None = None

    # ---- lifecycle ----------------------------------------------------------------------

    def start(self) -> None:
        if self._reader is not None:
            raise RuntimeError("console already started")
        self._writer = threading.Thread(target=self._write_loop, name="console-writer", daemon=True)
        self._reader = threading.Thread(target=self._read_loop, name="console-reader", daemon=True)
        self._writer.start()
        self._reader.start()
        self.say("console ready: type help for commands")

    def stop(self, timeout: float = 2.0) -> None:
        """Stop reading and flush what is still to be written."""
        self._stop.set()
        self._lines.put(None)
        for thread in (self._reader, self._writer):
            if thread is not None and thread is not threading.current_thread():
                thread.join(timeout)

    @property
    def reading(self) -> bool:
        """False once input ended or the console was stopped."""
        return self._reader is not None and self._reader.is_alive()

    # ---- output -------------------------------------------------------------------------

    def say(self, text: str) -> None:
        """Queue whole lines for the terminal; never blocks the caller."""
        self._lines.put(text)

    def notify(self, event: Event) -> None:
        """Show an event (watchdog trip, fault, hold) on its own line."""
        self.say(f"[{event.kind}] {event.message}")

    def _write_loop(self) -> None:
        while True:
            try:
                text = self._lines.get(timeout=self._status_check_s)
            except queue.Empty:
                text = ""
                if self._stop.is_set():
                    return
            if text is None:
                self._drain()
                return
            if text:
                self._write(text)
            self._status_if_changed()

    def _drain(self) -> None:
        while True:
            try:
                text = self._lines.get_nowait()
            except queue.Empty:
                return
            if text:
                self._write(text)

    def _write(self, text: str) -> None:
        try:
            self._output.write(text + "\n")
            self._output.flush()
        except (OSError, ValueError):  # terminal gone: the episode goes on without it
            pass

    def _status_line(self) -> tuple[tuple[object, ...], str]:
        """(change key, text) of the status; a part still starting or already gone is said, not raised."""
        assert self._status is not None
        try:
            status = self._status()
        except Exception as error:
            text = f"[status] unavailable: {type(error).__name__}: {error}"
            return (text,), text
        return status.key(), status.line()

    def _status_if_changed(self) -> None:
        if self._status is None:
            return
        key, text = self._status_line()
        if key != self._status_key:
            self._status_key = key
            self._write(text)

    # ---- input --------------------------------------------------------------------------

    def _read_loop(self) -> None:
        try:
            fd = self._input.fileno()
        except (AttributeError, OSError, ValueError):
            fd = None
        if fd is None:
            while not self._stop.is_set():
                line = self._input.readline()
                if not line:
                    break
                self.handle_line(line if isinstance(line, str) else line.decode("utf-8", "replace"))
        else:
            self._read_fd(fd)
        if not self._stop.is_set():
            self.say("console input closed; the episode continues (Ctrl-C ends it)")

    def _read_fd(self, fd: int) -> None:
        decoder = codecs.getincrementaldecoder("utf-8")("replace")
        pending = ""
        while not self._stop.is_set():
            ready, _, _ = select.select([fd], [], [], POLL_S)
            if not ready:
                continue
            try:
                data = os.read(fd, 4096)
            except OSError:  # EIO: the pty's other side closed
                data = b""
            if not data:
                if pending.strip():
                    self.handle_line(pending)
                return
            pending += decoder.decode(data)
            *lines, pending = pending.replace("\r\n", "\n").replace("\r", "\n").split("\n")
            for line in lines:
                self.handle_line(line)

    def handle_line(self, line: str) -> None:
        """Apply one operator line; answer it; report it as a GuidanceEvent."""
        line = line.strip()
        if not line:
            return
        if line.lower() == "status":
            self._show_status()
            return
        try:
            command = parse_line(line, self.image_size)
        except GuidanceError as error:
            self.say(f"error: {error}")
            self._report(line, None, applied=False, error=str(error), instruction=None)
            return
        parsed = describe(command)
        if isinstance(command, NewTask | SetPoint | SetPick | SetPlace | SetTrace | ClearGuidance):
            directive = self._change(command)
            instruction = build_instruction(directive.task, directive.guidance, self.image_size)
            self.say(f"ok: epoch {directive.epoch}, guidance {describe_guidance(directive.guidance)}")
            self.say(f"instruction: {instruction}")
            self._report(line, parsed, applied=True, error=None, instruction=instruction)
            return
        if isinstance(command, Hold):
            if self._on_hold is not None:
                self._on_hold("operator typed stop")
            self.say("ok: holding position (type go to resume)")
        elif isinstance(command, Resume):
            resumed = self._on_resume() if self._on_resume is not None else True
            if resumed:
                self.say("ok: resuming, easing in from the measured pose")
            else:
                self.say("go refused: still held, see above")
        elif isinstance(command, Quit):
            self.say("ok: ending the episode")
            if self._on_quit is not None:
                self._on_quit()
        elif isinstance(command, Help):
            self.say(HELP_TEXT + "\n" + STATUS_HELP)
        self._report(line, parsed, applied=True, error=None, instruction=None)

    def _change(self, command: object) -> Directive:
        if isinstance(command, NewTask):
            return self._directives.update(task=command.text)
        current = self._directives.current()
        return self._directives.update(guidance=apply(command, current.guidance))  # type: ignore[arg-type]

    def _show_status(self) -> None:
        if self._status is None:
            directive = self._directives.current()
            self.say(f"[status] epoch {directive.epoch} | guidance {describe_guidance(directive.guidance)}")
        else:
            self.say(self._status_line()[1])

    def _report(
        self, line: str, parsed: dict | None, *, applied: bool, error: str | None, instruction: str | None
    ) -> None:
        if self._on_guidance_event is not None:
            self._on_guidance_event(
                GuidanceEvent(
                    stamp_ns=wall_ns(), line=line, parsed=parsed, applied=applied, error=error, instruction=instruction
                )
            )
