"""What a session's consumers (recorder, viewer, console, probes) are fed, through one protocol.

A consumer subclasses `Subscriber` and overrides the kinds of message it takes; the others
stay no-ops. The session holds one `Subscribers` list and hands its methods to the
producers (camera pumps, the CAN tap, the control loop, the workers, the console), so each
message is fanned out once, in subscription order, on the producer's thread. A subscriber
must therefore never block: the recorder and the viewer queue and drop.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable
from typing import Any, Protocol

from gta_core.messages import (
    ActionChunk,
    ArmState,
    CanFrame,
    Event,
    Frame,
    GuidanceEvent,
    JointCommand,
    ReasoningState,
)


class Subscriber(Protocol):
    """One method per kind of message a session fans out; each defaults to ignoring it."""

    def on_frame(self, frame: Frame) -> None:
        """A captured camera frame (every frame, from the camera pumps)."""

    def on_state(self, state: ArmState) -> None:
        """A measured arm state, once per feedback cycle."""

    def on_can(self, frame: CanFrame) -> None:
        """A raw CAN frame heard or sent on the arm's bus."""

    def on_command(self, command: JointCommand) -> None:
        """A command the control loop sent (every tick)."""

    def on_reasoning(self, state: ReasoningState) -> None:
        """A published reasoning (chain of thought) of the reasoner."""

    def on_chunk(self, chunk: ActionChunk) -> None:
        """An action chunk the actor submitted."""

    def on_guidance(self, event: GuidanceEvent) -> None:
        """A line the operator typed, or the up-front flags, with what came of it."""

    def on_event(self, event: Event) -> None:
        """A lifecycle, watchdog, fault or transition event."""


class Subscribers(Subscriber):
    """Fans each message out to every subscriber in order. A failing subscriber is reported
    once per kind and never stops the rest: a consumer's bug must not take down the producer."""

    def __init__(self, subscribers: Iterable[Subscriber] = ()) -> None:
        self._subscribers = list(subscribers)
        self._failed: set[tuple[str, int]] = set()

    def subscribe(self, subscriber: Subscriber) -> None:
        """Add `subscriber` after the ones already fed."""
        self._subscribers.append(subscriber)

    def on_frame(self, frame: Frame) -> None:
        self._fan_out("on_frame", frame)

    def on_state(self, state: ArmState) -> None:
        self._fan_out("on_state", state)

    def on_can(self, frame: CanFrame) -> None:
        self._fan_out("on_can", frame)

    def on_command(self, command: JointCommand) -> None:
        self._fan_out("on_command", command)

    def on_reasoning(self, state: ReasoningState) -> None:
        self._fan_out("on_reasoning", state)

    def on_chunk(self, chunk: ActionChunk) -> None:
        self._fan_out("on_chunk", chunk)

    def on_guidance(self, event: GuidanceEvent) -> None:
        self._fan_out("on_guidance", event)

    def on_event(self, event: Event) -> None:
        self._fan_out("on_event", event)

    def _fan_out(self, method: str, message: Any) -> None:
        for i, subscriber in enumerate(self._subscribers):
            deliver: Callable[[Any], None] = getattr(subscriber, method)
            try:
                deliver(message)
            except Exception as exc:  # a subscriber bug must not take the producer thread down
                if (method, i) not in self._failed:
                    self._failed.add((method, i))
                    print(f"warning: {method.removeprefix('on_')} sink {deliver.__qualname__} failed: {exc}", file=sys.stderr)
