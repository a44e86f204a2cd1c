"""Recorder under the sustained load of a real episode.

Two 640x480 cameras at 30 FPS (textured, moving images), arm state and commands at 200 Hz,
~4,000 CAN frames/s each way, a reasoning message every 0.5 s, for --seconds. Prints drops
(target: none), the writer thread's CPU per second of episode (target: under 20 % of one
core, JPEG encoding included) against a JPEG-only baseline measured in the same run, the
producers' call latency percentiles, and the file size per minute.

    .venv/bin/python bench/bench_recorder.py --seconds 20
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from recording_samples import arm_state, textured_image  # noqa: E402

from gta_app.recording.writer import Recorder  # noqa: E402
from gta_core.clock import wall_ns  # noqa: E402
from gta_core.messages import CanFrame, CoT, Frame, JointCommand, ReasoningState  # noqa: E402

FPS = 30
ARM_HZ = 200
CAN_PER_TICK = 20  # per direction per 200 Hz tick: 4,000 frames/s each way


def run_at(rate_hz: float, seconds: float, stop: threading.Event, tick) -> None:  # noqa: ANN001
    """Call tick(i) at rate_hz on absolute deadlines (no drift) until `seconds` pass."""
    start = time.monotonic()
    i = 0
    while not stop.is_set():
        due = start + i / rate_hz
        if due - start >= seconds:
            return
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        tick(i)
        i += 1


def jpeg_baseline(images: list[np.ndarray], quality: int) -> float:
    """CPU seconds to JPEG-encode one frame the way the recorder does (RGB->BGR, cv2)."""
    start = time.thread_time()
    for image in images:
        cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), (cv2.IMWRITE_JPEG_QUALITY, quality))
    return (time.thread_time() - start) / len(images)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--jpeg-quality", type=int, default=90)
    parser.add_argument("--out", type=Path, default=None, help="directory for the file (default: a temp dir)")
    args = parser.parse_args()

    images = {cam: [textured_image(480, 640, k / 4 + (cam == "wrist")) for k in range(30)] for cam in ("primary", "wrist")}
    per_frame_jpeg_s = jpeg_baseline(images["primary"] + images["wrist"], args.jpeg_quality)
    cot = CoT(task="put the cup on the plate", subtasks=("reach", "grasp", "place"), current="reach",
              objects=(("cup", (120, 300, 260, 480)), ("plate", (600, 500, 820, 640))),
              pick=("cup", (120, 300, 260, 480)), place=(600, 500, 820, 640), affordance=(190, 390),
              gripper_path=tuple((190 + 40 * k, 390 - 10 * k) for k in range(10)))

    with tempfile.TemporaryDirectory() as tmp:
        path = (args.out or Path(tmp)) / f"bench_{time.strftime('%H%M%S')}.mcap"
        recorder = Recorder(path, {"task": "bench"}, jpeg_quality=args.jpeg_quality)
        stop = threading.Event()
        latencies: list[float] = []

        def timed(call, *a) -> None:  # noqa: ANN001
            t = time.perf_counter()
            call(*a)
            latencies.append(time.perf_counter() - t)

        def camera(name: str):  # noqa: ANN202
            def tick(i: int) -> None:
                timed(recorder.record_frame, Frame(name, wall_ns(), i + 1, images[name][i % 30]))
            return tick

        def arm(i: int) -> None:
            stamp = wall_ns()
            q = np.sin(np.arange(6) + i / 200)
            timed(recorder.record_state, arm_state(stamp, q))
            timed(recorder.record_command, JointCommand(stamp, q + 0.001, 0.03))
            for k in range(CAN_PER_TICK):
                timed(recorder.record_can, CanFrame(stamp + k, 0x251 + k % 6, bytes(range(k % 8, k % 8 + 8)), "rx"))
                timed(recorder.record_can, CanFrame(stamp + k, 0x155 + k % 3, bytes(8), "tx"))

        def reasoning(i: int) -> None:
            state = ReasoningState(version=i, epoch=0, source_stamp_ns=wall_ns(), instruction=cot.task, cot_text="x" * 600,
                                   cot=cot, features=None, timings={"generate": 480.0})
            timed(recorder.record_reasoning, state)

        producers = [
            threading.Thread(target=run_at, args=(FPS, args.seconds, stop, camera("primary"))),
            threading.Thread(target=run_at, args=(FPS, args.seconds, stop, camera("wrist"))),
            threading.Thread(target=run_at, args=(ARM_HZ, args.seconds, stop, arm)),
            threading.Thread(target=run_at, args=(2, args.seconds, stop, reasoning)),
        ]
        for thread in producers:
            thread.start()
        for thread in producers:
            thread.join()
        recorder.close()
        stats = recorder.stats()
        size = path.stat().st_size

    written = sum(stats.written.values())
    frames = sum(v for k, v in stats.written.items() if k.endswith("/image"))
    jpeg_cpu = frames * per_frame_jpeg_s
    lat = np.array(latencies) * 1e6
    print(f"episode: {args.seconds:.0f} s, {written} messages written ({written / args.seconds:.0f}/s), {frames} frames")
    print(f"dropped: {stats.total_dropped} {dict(stats.dropped) if stats.dropped else ''}")
    print(f"recorder CPU: {stats.cpu_s:.2f} s = {100 * stats.cpu_s / args.seconds:.1f} % of one core "
          f"(target < 20 %)")
    print(f"  baseline, JPEG encoding alone: {100 * jpeg_cpu / args.seconds:.1f} % of one core "
          f"({per_frame_jpeg_s * 1e3:.2f} ms/frame); recorder / JPEG = {stats.cpu_s / jpeg_cpu:.2f}x")
    print(f"producer call latency: p50 {np.percentile(lat, 50):.1f} us, p99 {np.percentile(lat, 99):.1f} us, "
          f"max {lat.max():.0f} us")
    print(f"file: {size / 1e6:.1f} MB = {size / 1e6 * 60 / args.seconds:.0f} MB per minute")


if __name__ == "__main__":
    main()
