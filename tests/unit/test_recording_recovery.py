"""A recorder killed mid-episode loses at most about a second, and the rest can be recovered."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.writer import IndexType, Writer
from typer.testing import CliRunner

from gta_app.cli import app
from gta_app.recording import topics
from gta_app.recording.inspect import inspect_recording
from gta_app.recording.reader import RecordingError, open_recording, recover
from gta_app.recording.writer import Recorder
from gta_core import names
from gta_core.messages import CanFrame, Event, Frame
from recording_samples import arm_state, chunk_offsets, corrupt_chunk, textured_image

HERE = Path(__file__).resolve().parents[1]  # the tests folder, with the sample helpers
T0 = 1_765_000_000_000_000_000

CHILD = """
import sys, time
import numpy as np
sys.path.insert(0, {here!r})
from gta_app.recording.writer import Recorder
from gta_core.clock import wall_ns
from gta_core.messages import CanFrame, Event, Frame
from recording_samples import arm_state, chunk_offsets, corrupt_chunk, textured_image

images = [textured_image(120, 160, k / 5) for k in range(6)]
rec = Recorder({path!r}, {{"task": "killed mid-episode"}})
rec.record_event(Event(wall_ns(), "episode_start", "go"))
n = 0
while True:
    stamp = wall_ns()
    if rec.record_state(arm_state(stamp, np.full(6, n * 1e-4))):
        print(stamp, flush=True)
    rec.record_can(CanFrame(stamp, 0x2A5, n.to_bytes(8, "little"), "rx"))
    if n % 6 == 0:
        rec.record_frame(Frame("primary", stamp, n // 6 + 1, images[n % 36 // 6]))
    n += 1
    time.sleep(0.005)
"""


@pytest.fixture(scope="module")
def killed(tmp_path_factory):
    """A recording whose writer process was SIGKILLed after ~2.5 s, and what it had printed."""
    path = tmp_path_factory.mktemp("killed") / "episode.mcap"
    child = subprocess.Popen([sys.executable, "-c", CHILD.format(here=str(HERE), path=str(path))],
                             stdout=subprocess.PIPE, text=True)
    printed: list[int] = []
    first = None
    try:
        for line in child.stdout:
            printed.append(int(line))
            first = first or time.monotonic()
            if time.monotonic() - first > 2.5:
                break
        kill_ns = time.time_ns()
        child.send_signal(signal.SIGKILL)
        printed += [int(line) for line in child.stdout.read().split()]
    finally:
        child.kill()
        child.wait()
    assert child.returncode == -signal.SIGKILL
    return path, printed, kill_ns


def test_recovery_keeps_everything_older_than_a_second_before_the_kill(killed, tmp_path):
    path, printed, kill_ns = killed
    with open_recording(path) as truncated:
        assert truncated.truncated and truncated.truncation.offset <= path.stat().st_size
        readable = [m.log_time_ns for m in truncated.messages(names.ROBOT_STATE)]

    report = recover(path, tmp_path / "fixed.mcap")
    assert report.truncation is not None and report.metadata == 1
    with open_recording(tmp_path / "fixed.mcap") as fixed:
        assert not fixed.truncated
        assert fixed.metadata["task"] == "killed mid-episode"
        kept = [m.log_time_ns for m in fixed.messages(names.ROBOT_STATE)]
        events = [m.data["kind"] for m in fixed.messages(names.EVENTS)]
    assert kept == readable == sorted(kept)
    assert report.per_topic[names.ROBOT_STATE] == len(kept)
    assert set(kept) <= set(printed)
    # Flushed once a second: what was recorded over ~1 s before the kill is on disk (0.25 s of slack
    # for scheduling on a busy machine).
    old_enough = [s for s in printed if s < kill_ns - 1_250_000_000]
    assert len(old_enough) > 50
    missing = sorted(set(old_enough) - set(kept))
    assert not missing, f"{len(missing)} states lost, newest {(kill_ns - missing[-1]) / 1e9:.2f} s before the kill"
    assert events[0] == "episode_start"


def test_inspect_says_truncated_and_still_reports_what_is_readable(killed, tmp_path):
    path, _, _ = killed
    report = inspect_recording(path)
    assert report.truncation is not None
    counts = {t.topic: t.count for t in report.topics}
    assert counts[names.ROBOT_STATE] > 50 and abs(counts[names.CAN_RX] - counts[names.ROBOT_STATE]) <= 1  # a flush may split a tick
    rate = next(t.rate_hz for t in report.topics if t.topic == names.ROBOT_STATE)
    assert 20 < rate < 210

    result = CliRunner().invoke(app, ["inspect", str(path)])
    assert result.exit_code == 0, result.output
    assert "TRUNCATED" in result.output and "gta-app recover" in result.output
    assert "/robot/state" in result.output and "killed mid-episode" in result.output

    fixed = tmp_path / "fixed.mcap"
    result = CliRunner().invoke(app, ["recover", str(path), "-o", str(fixed)])
    assert result.exit_code == 0 and "cut at byte" in result.output
    result = CliRunner().invoke(app, ["inspect", str(fixed)])
    assert result.exit_code == 0 and "TRUNCATED" not in result.output
    assert inspect_recording(fixed).message_count == report.message_count


def test_recover_refuses_to_overwrite_and_rejects_non_mcap(killed, tmp_path):
    path, _, _ = killed
    existing = tmp_path / "taken.mcap"
    existing.write_bytes(b"keep me")
    result = CliRunner().invoke(app, ["recover", str(path), "-o", str(existing)])
    assert result.exit_code == 2 and "already exists" in result.output
    assert existing.read_bytes() == b"keep me"

    text = tmp_path / "notes.txt"
    text.write_text("not a recording\n")
    result = CliRunner().invoke(app, ["recover", str(text), "-o", str(tmp_path / "out.mcap")])
    assert result.exit_code == 2 and "not an MCAP file" in result.output
    assert not (tmp_path / "out.mcap").exists()
    result = CliRunner().invoke(app, ["inspect", str(text)])
    assert result.exit_code == 2 and "not an MCAP file" in result.output


def test_inspect_reports_rates_and_stream_gaps_but_not_quiet_topics(tmp_path):
    path = tmp_path / "gaps.mcap"
    with Recorder(path, {"task": "gaps"}) as recorder:
        stamps = [T0 + i * 10_000_000 for i in range(100)] + [T0 + 1_790_000_000 + i * 10_000_000 for i in range(100)]
        for stamp in stamps:  # 100 Hz with one 0.8 s hole
            recorder.record_state(arm_state(stamp, [0.0] * 6))
        recorder.record_event(Event(T0, "episode_start", "go"))
        recorder.record_event(Event(T0 + 2_500_000_000, "episode_end", "done"))
    report = inspect_recording(path, gap_threshold_s=0.2)
    (state,) = [t for t in report.topics if t.topic == names.ROBOT_STATE]
    assert state.count == 200 and state.largest_gap_ns == 800_000_000
    assert state.rate_hz == pytest.approx(199 / 2.78)
    assert [(g.topic, g.start_ns, g.length_ns) for g in report.gaps] == [(names.ROBOT_STATE, T0 + 990_000_000, 800_000_000)]
    assert report.duration_s == pytest.approx(2.78) and report.truncation is None
    assert names.CAN_RX in report.empty_topics


def _finished_recording(path: Path) -> None:
    with Recorder(path, {"task": "cut"}, chunk_size=64 * 1024) as recorder:
        for i in range(300):
            recorder.record_state(arm_state(T0 + i * 5_000_000, [i * 0.001] * 6))
            recorder.record_can(CanFrame(T0 + i * 5_000_000, 0x2A1, bytes([i % 256]), "rx"))
            if i % 10 == 0:
                recorder.record_frame(Frame("wrist", T0 + i * 5_000_000, i + 1, textured_image(120, 160, i / 10)))
        recorder.record_event(Event(T0 + 2_000_000_000, "episode_end", "done"))


@pytest.mark.parametrize("keep", [0.35, 0.6, 0.9])
def test_any_cut_reads_a_clean_prefix_of_chunks_and_recovers(tmp_path, keep):
    whole = tmp_path / "whole.mcap"
    _finished_recording(whole)
    with open_recording(whole) as recording:
        all_states = [m.log_time_ns for m in recording.messages(names.ROBOT_STATE)]
        total = sum(1 for _ in recording.messages())
    cut = tmp_path / "cut.mcap"
    shutil.copy(whole, cut)
    os.truncate(cut, int(whole.stat().st_size * keep))

    with open_recording(cut) as recording:
        assert recording.truncated
        states = [m.log_time_ns for m in recording.messages(names.ROBOT_STATE)]
        readable = sum(1 for _ in recording.messages())
    assert states == all_states[: len(states)]  # a prefix: nothing invented, nothing reordered
    assert 0 < len(states) and readable < total
    report = recover(cut, tmp_path / "fixed.mcap")
    assert report.per_topic[names.ROBOT_STATE] == len(states)
    assert report.truncation.offset <= cut.stat().st_size
    with open_recording(tmp_path / "fixed.mcap") as fixed:
        assert [m.log_time_ns for m in fixed.messages(names.ROBOT_STATE)] == states


def test_a_cut_in_the_summary_is_truncated_but_loses_no_message(tmp_path):
    whole = tmp_path / "whole.mcap"
    _finished_recording(whole)
    cut = tmp_path / "cut.mcap"
    shutil.copy(whole, cut)
    os.truncate(cut, whole.stat().st_size - 30)  # inside the footer
    with open_recording(whole) as recording, open_recording(cut) as damaged:
        assert damaged.truncated and "every data record intact" in damaged.truncation.reason
        assert [m.log_time_ns for m in damaged.messages()] == [m.log_time_ns for m in recording.messages()]


def _raw_recording(path: Path, metadata: dict[str, str] | None) -> None:
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        if metadata is not None:
            writer.add_metadata(topics.EPISODE_METADATA, metadata)
        writer.finish()


def test_schema_version_is_checked(tmp_path):
    future = tmp_path / "future.mcap"
    _raw_recording(future, {"task": "t", "schema_version": "2"})
    with pytest.raises(RecordingError, match=r"schema version 2; this gta-app reads version\(s\) 1"):
        open_recording(future)
    garbled = tmp_path / "garbled.mcap"
    _raw_recording(garbled, {"task": "t", "schema_version": "one"})
    with pytest.raises(RecordingError, match="not an integer"):
        open_recording(garbled)
    foreign = tmp_path / "foreign.mcap"
    _raw_recording(foreign, None)
    with pytest.raises(RecordingError, match="not a gta-app recording"):
        open_recording(foreign)
    current = tmp_path / "current.mcap"
    _raw_recording(current, {"task": "t", "schema_version": str(topics.SCHEMA_VERSION)})
    with open_recording(current) as recording:
        assert recording.schema_version == 1 and list(recording.messages()) == []


def test_files_without_message_indexes_are_read_in_full(tmp_path):
    path = tmp_path / "chunk_index_only.mcap"
    with open(path, "wb") as f:
        writer = Writer(f, index_types=IndexType.CHUNK | IndexType.METADATA)
        writer.start()
        writer.add_metadata(topics.EPISODE_METADATA, {"schema_version": "1"})
        channel = writer.register_channel(names.EVENTS, "json", writer.register_schema("gta_app.Event", "jsonschema", b"{}"))
        writer.add_message(channel, T0 + 2, b'{"kind":"hold","message":"b"}', T0 + 2)
        writer.add_message(channel, T0 + 1, b'{"kind":"resume","message":"a"}', T0 + 1)
        writer.finish()
    with open_recording(path) as recording:
        assert not recording.truncated
        assert [(m.log_time_ns, m.data["kind"]) for m in recording.messages(names.EVENTS)] == [
            (T0 + 1, "resume"), (T0 + 2, "hold")]


def _messages_by_chunk(path: Path) -> list[list[tuple]]:
    """Every message of every chunk of a finished file, chunk by chunk in file order."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk

    with open_recording(path) as recording:
        topic_of = {cid: ch.topic for cid, ch in recording._channels.items()}
    chunks = []
    with open(path, "rb") as f:
        for offset, _ in chunk_offsets(path):
            f.seek(offset + 1 + 8)
            records = breakup_chunk(Chunk.read(ReadDataStream(f)), validate_crc=True)
            chunks.append([(topic_of[m.channel_id], m.log_time, m.sequence, m.data) for m in records if isinstance(m, Message)])
    return chunks


def test_recover_skips_a_corrupt_chunk_and_keeps_every_intact_chunk_after_it(tmp_path):
    damaged = tmp_path / "damaged.mcap"
    _finished_recording(damaged)
    chunks = _messages_by_chunk(damaged)
    assert len(chunks) >= 4
    middle = len(chunks) // 2
    offset = corrupt_chunk(damaged, middle)
    report = recover(damaged, tmp_path / "fixed.mcap")
    assert [(c.offset, c.start_ns) for c in report.skipped] == [(offset, min(m[1] for m in chunks[middle]))]
    assert report.truncation is None
    expected = sorted(m for i, chunk in enumerate(chunks) if i != middle for m in chunk)
    with open_recording(tmp_path / "fixed.mcap") as fixed:
        assert not fixed.truncated and fixed.metadata["task"] == "cut"
        kept = sorted((m.topic, m.log_time_ns, m.sequence, m.data) for m in fixed.messages(decode=False))
    assert kept == expected  # every message of every intact chunk, before and after the corrupt one
    assert report.messages == len(expected)


def test_recover_keeps_the_channels_when_the_first_chunk_is_corrupt(tmp_path):
    damaged = tmp_path / "damaged.mcap"
    _finished_recording(damaged)
    chunks = _messages_by_chunk(damaged)
    corrupt_chunk(damaged, 0)
    report = recover(damaged, tmp_path / "fixed.mcap")
    assert len(report.skipped) == 1 and report.truncation is None
    assert report.messages == sum(len(chunk) for chunk in chunks[1:])


def test_a_corrupt_chunk_is_one_error_in_inspect_and_recover_says_what_it_skipped(tmp_path):
    damaged = tmp_path / "damaged.mcap"
    _finished_recording(damaged)
    offset = corrupt_chunk(damaged, 1)
    result = CliRunner().invoke(app, ["inspect", str(damaged)])
    assert result.exit_code == 2
    assert result.output.startswith(f"error: {damaged}: the chunk at byte {offset} is corrupt (")
    assert f"gta-app recover {damaged} -o FIXED.mcap" in result.output
    assert len(result.output.strip().splitlines()) == 1
    result = CliRunner().invoke(app, ["recover", str(damaged), "-o", str(tmp_path / "fixed.mcap")])
    assert result.exit_code == 0, result.output
    assert f"skipped the corrupt chunk at byte {offset}" in result.output
