"""gta-hdf5 export throughput per image compression, against decoding the same JPEGs alone.

A synthetic episode like `record` writes (200 Hz follower states, two 640x480 cameras at
30 fps with camera-like texture and noise) is exported `--repeats` times per compression.
The baseline, in the same run, only decodes every recorded JPEG once, the least work any
export must do; the ratio says what resampling, HDF5 writing and compression cost on top.
Also printed: bytes per row against the raw 2 x 921,600 bytes.

    .venv/bin/python bench/bench_export.py [--seconds 10] [--repeats 3] [--recording EP.mcap]

`--recording` exports a real episode instead (e.g. one from `gta-app record --sim`).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from recording_samples import arm_state, textured_image  # noqa: E402

from gta_app.export import COMPRESSIONS, export_gta_hdf5  # noqa: E402
from gta_app.recording.reader import open_recording  # noqa: E402
from gta_app.recording.writer import Recorder  # noqa: E402
from gta_core import names  # noqa: E402
from gta_core.messages import Frame  # noqa: E402


def write_episode(path: Path, seconds: float) -> None:
    t0 = 1_700_000_000_000_000_000
    with Recorder(path, {"task": "pick up the red cup"}, frame_queue_size=100_000) as recorder:
        for k in range(int(seconds * 200) + 1):
            q = np.array([0.1, 1.2, -0.8, 0.0, 0.5, 0.0]) + 0.05 * np.sin(k / 50.0)
            recorder.record_state(arm_state(t0 + k * 5_000_000, q, 0.03))
        for camera in names.CAMERA_ROLES:
            for seq in range(1, int(seconds * 30) + 1):
                rgb = textured_image(480, 640, phase=seq * 0.05 + (camera == "wrist"))
                recorder.record_frame(Frame(camera, t0 + seq * 33_333_333, seq, rgb))


def decode_all(path: Path) -> int:
    count = 0
    with open_recording(path) as recording:
        for camera in names.CAMERA_ROLES:
            for message in recording.messages(names.image_topic(camera)):
                cv2.imdecode(np.frombuffer(message.data.data, np.uint8), cv2.IMREAD_COLOR)
                count += 1
    return count


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--recording", type=Path, help="export this recording instead of a synthetic episode")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        source = args.recording or Path(tmp) / "episode.mcap"
        if args.recording is None:
            write_episode(source, args.seconds)
        baseline = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            frames = decode_all(source)
            baseline.append(time.perf_counter() - start)
        base_s = float(np.median(baseline))
        print(f"{source.name}: {frames} recorded frames, {args.repeats} repeats (median)")
        print(f"| storage | export s | ms/row | rows/s | vs decode-only | kB/row (raw {2 * 480 * 640 * 3 / 1e3:.0f}) |")
        print(f"| decode only (baseline) | {base_s:.2f} | - | - | x1.00 | - |")
        for compression in COMPRESSIONS:
            export = []
            for i in range(args.repeats):
                start = time.perf_counter()
                report = export_gta_hdf5([source], Path(tmp) / f"{compression}{i}", compression=compression)
                export.append(time.perf_counter() - start)
            rows = report.episodes[0].frames
            size = report.episodes[0].output.stat().st_size
            export_s = float(np.median(export))
            print(f"| {compression} | {export_s:.2f} | {export_s / rows * 1e3:.1f} | {rows / export_s:.1f} | "
                  f"x{export_s / base_s:.2f} | {size / rows / 1e3:.0f} |")


if __name__ == "__main__":
    main()
