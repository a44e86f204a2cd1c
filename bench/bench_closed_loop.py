"""PiperArm + SimPiper closed loop at 200 Hz on a virtual bus: how well are deadlines kept?

Each tick reads `state()`, computes a smooth joint target and sends one control cycle.
Ticks are scheduled on absolute deadlines (no drift); the loop sleeps until `spin_s`
before the deadline and busy-waits the rest. The baseline, run first in the same
process, is a plain `time.sleep` to each deadline. Period error = tick start minus its
deadline. The measured loop also shortens the GIL switch interval, since a tick that
wakes while the RX or firmware thread holds the GIL otherwise waits up to 5 ms.
Run: `.venv/bin/python bench/bench_closed_loop.py [--seconds 10]`.
"""

from __future__ import annotations

import argparse
import sys
import time
import uuid

import numpy as np

from drivers.piper.arm import PiperArm
from drivers.piper.sim import SimPiper

Q_CENTRE = np.array([0.0, 0.8, -0.8, 0.0, 0.3, 0.0])
Q_SWING = np.array([0.3, 0.2, -0.2, 0.4, 0.2, 0.5])


def wait_until(deadline: float, spin_s: float) -> None:
    """Sleep until `spin_s` before `deadline`, then spin to it.

    The spin yields (`sleep(0)`) on every turn: a bare busy loop would hold the GIL for a
    whole switch interval (5 ms) and starve the CAN RX and firmware threads.
    """
    coarse = deadline - spin_s - time.perf_counter()
    if coarse > 0:
        time.sleep(coarse)
    while time.perf_counter() < deadline:
        time.sleep(0)


def run(arm: PiperArm, sim: SimPiper, seconds: float, rate_hz: float, spin_s: float) -> dict[str, float]:
    period = 1.0 / rate_hz
    ticks = int(seconds * rate_hz)
    errors = np.empty(ticks)
    work = np.empty(ticks)
    tracking = np.empty(ticks)
    start = time.perf_counter() + period
    for k in range(ticks):
        deadline = start + k * period
        wait_until(deadline, spin_s)
        t0 = time.perf_counter()
        errors[k] = t0 - deadline
        state = arm.state()
        target = Q_CENTRE + Q_SWING * np.sin(2 * np.pi * 0.25 * k * period)
        arm.command(target, 0.03)
        work[k] = time.perf_counter() - t0
        if state is not None:
            tracking[k] = float(np.max(np.abs(state.q - sim.true_state()[0])))
    ms = 1e3
    return {
        "p50_ms": float(np.percentile(np.abs(errors), 50) * ms),
        "p99_ms": float(np.percentile(np.abs(errors), 99) * ms),
        "max_ms": float(np.max(np.abs(errors)) * ms),
        "late_ticks": int(np.sum(errors > period)),
        "work_p50_ms": float(np.percentile(work, 50) * ms),
        "work_p99_ms": float(np.percentile(work, 99) * ms),
        "feedback_lag_rad_p99": float(np.percentile(tracking, 99)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--baseline-seconds", type=float, default=3.0)
    parser.add_argument("--rate-hz", type=float, default=200.0)
    parser.add_argument("--spin-ms", type=float, default=1.0)
    parser.add_argument("--switch-interval-ms", type=float, default=0.5,
                        help="GIL switch interval; Python's default 5 ms lets the RX thread delay a tick by that much")
    args = parser.parse_args()
    default_switch_s = sys.getswitchinterval()

    channel = f"bench-{uuid.uuid4().hex}"
    with SimPiper(channel, q0=Q_CENTRE) as sim:
        arm = PiperArm("virtual", channel, speed_percent=100)
        arm.connect(timeout=3.0)
        try:
            baseline = run(arm, sim, args.baseline_seconds, args.rate_hz, spin_s=0.0)
            sys.setswitchinterval(args.switch_interval_ms / 1e3)
            ours = run(arm, sim, args.seconds, args.rate_hz, spin_s=args.spin_ms / 1e3)
            sys.setswitchinterval(default_switch_s)
            final = arm.state()
        finally:
            arm.close()
    print(f"{args.rate_hz:.0f} Hz closed loop, PiperArm + SimPiper on a virtual bus")
    for name, result in (
        (f"sleep only, switch interval {default_switch_s * 1e3:.1f} ms ({args.baseline_seconds:.0f} s)", baseline),
        (f"sleep + {args.spin_ms:.1f} ms spin, switch interval {args.switch_interval_ms:.1f} ms "
         f"({args.seconds:.0f} s)", ours),
    ):
        print(
            f"{name}: period error p50 {result['p50_ms']:.3f} ms  p99 {result['p99_ms']:.3f} ms  "
            f"max {result['max_ms']:.3f} ms  late ticks {result['late_ticks']}  "
            f"tick work p50/p99 {result['work_p50_ms']:.3f}/{result['work_p99_ms']:.3f} ms  "
            f"feedback vs truth p99 {result['feedback_lag_rad_p99']:.4f} rad"
        )
    print(f"p99 ratio sleep-only / sleep+spin: x{baseline['p99_ms'] / max(ours['p99_ms'], 1e-9):.1f}")
    if final is not None:
        print(f"faults at end: {final.faults or 'none'}; rates 0x2A5 {final.rates_hz.get(0x2A5, 0):.0f} Hz, "
              f"0x261 {final.rates_hz.get(0x261, 0):.0f} Hz; RX {arm.rx_frames} frames, TX errors {arm.tx_errors}")


if __name__ == "__main__":
    main()
