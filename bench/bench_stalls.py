"""Whole-process stalls in `gta-app run --sim`: how long, how often, and whose.

One real `Session` on the simulated cell (tiny model, recorder on, viewer off, a scenario of
bench_run.py: `busy` = both workers flat out with the setup as it ships, `idle` = workers
not started; watchdog trips resumed as an operator would) with three witnesses:
  - a detector thread in the process that sleeps 1 ms at a time and notes each wake-up
    more than --threshold-ms late, with the CPU time every thread of the process used
    meanwhile (per-thread CPU clocks) and the process's own CPU time;
  - the same detector in a separate process started alongside: a stall both see at once is
    the machine (other processes, the hypervisor), one only ours sees is our process;
  - with --stacks, `faulthandler.dump_traceback_later`, re-armed every 10 ms by the detector:
    its C thread needs no interpreter lock, so a stall longer than --dump-after-ms writes
    every Python thread's stack as it stands in the middle of the stall. It reads the other
    threads' frames without the lock, and with dozens of dumps in a run it has crashed the
    process it inspects (SIGSEGV): off by default;
and `gc.callbacks` timing every collection.

A stall over which our process used about its length in CPU is our process running while the
detector waited for the interpreter lock (one thread with most of it: that thread holding
the lock); one with little CPU used by anyone is the process not being run at all.

    .venv/bin/python bench/bench_stalls.py --seconds 30 [--scenario idle] [--stacks]
"""

from __future__ import annotations

import argparse
import faulthandler
import gc
import io
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bench_run import TASK, GcPauses, Probe, SCENARIOS, probed_session, resumer

PERIOD_S = 0.001
REARM_EVERY = 10  # detector loops between re-arming the traceback dump
IDLE = re.compile(r"(wait|_wait_for_tstate_lock|sleep|recv|_recv_internal|get|select|readline|join|"
                  r"wait_newer|_worker|_recv|accept) \(")  # innermost frames of a thread that is waiting


def thread_cpu_clock(native_id: int) -> int:
    """Linux's CPU-time clock of thread `native_id` (MAKE_THREAD_CPUCLOCK(tid, CPUCLOCK_SCHED)).
    Unlike pthread_getcpuclockid, asking it about a thread that has just ended is an error
    (EINVAL), not undefined behaviour."""
    return (~native_id << 3) | 6


def detect(threshold_ns: int, running: Callable[[], bool], on_stall: Callable[[int, int], None],
           before_sleep: Callable[[], None] = lambda: None) -> None:
    """Sleep PERIOD_S at a time while `running()`; on_stall(end wall ns, late ns) per late wake-up."""
    previous = time.perf_counter_ns()
    while running():
        before_sleep()
        time.sleep(PERIOD_S)
        now = time.perf_counter_ns()
        late = now - previous - int(PERIOD_S * 1e9)
        previous = now
        if late > threshold_ns:
            on_stall(time.time_ns(), late)


def detect_for(threshold_ns: int, seconds: float) -> list[tuple[int, int]]:
    """The separate process's detector: its stalls over `seconds`."""
    end, stalls = time.monotonic() + seconds, []
    detect(threshold_ns, lambda: time.monotonic() < end, lambda t, late: stalls.append((t, late)))
    return stalls


class StallDetector(threading.Thread):
    """The in-process witness: late wake-ups, per-thread CPU over each, stacks mid-stall."""

    def __init__(self, threshold_ms: float, dump_after_ms: float | None, dump_file) -> None:  # type: ignore[no-untyped-def]
        super().__init__(name="stall-detector", daemon=True)
        self.threshold_ns = int(threshold_ms * 1e6)
        self.dump_after_s = None if dump_after_ms is None else dump_after_ms / 1e3
        self.dump_file = dump_file
        self.stalls: list[dict] = []
        self._halt = threading.Event()
        self._loops = 0
        self._cpu: dict[str, int] = {}
        self._process = 0

    def _thread_cpu(self) -> dict[str, int]:
        out = {}
        for thread in threading.enumerate():
            try:
                out[thread.name] = time.clock_gettime_ns(thread_cpu_clock(thread.native_id))
            except (OSError, TypeError):  # the thread ended meanwhile
                pass
        return out

    def run(self) -> None:
        detect(self.threshold_ns, lambda: not self._halt.is_set(), self._on_stall, self._before_sleep)
        if self.dump_after_s is not None:
            faulthandler.cancel_dump_traceback_later()

    def _before_sleep(self) -> None:
        if self.dump_after_s is not None and self._loops % REARM_EVERY == 0:
            faulthandler.dump_traceback_later(self.dump_after_s, file=self.dump_file)
        self._loops += 1
        self._cpu, self._process = self._thread_cpu(), time.process_time_ns()

    def _on_stall(self, end_ns: int, late_ns: int) -> None:
        cpu_now, process_now = self._thread_cpu(), time.process_time_ns()
        used = {name: (c - self._cpu.get(name, c)) / 1e6 for name, c in cpu_now.items()}
        top = sorted(((ms, name) for name, ms in used.items() if ms > 1.0), reverse=True)[:3]
        self.dump_file.write(f"== stall ended {end_ns}\n")  # the dumps above it were written during it
        self.dump_file.flush()
        self.stalls.append({"end_ns": end_ns, "late_ms": late_ns / 1e6,
                            "process_cpu_ms": (process_now - self._process) / 1e6,
                            "threads_cpu_ms": [(name, round(ms, 1)) for ms, name in top]})

    def stop(self) -> None:
        self._halt.set()
        self.join()


def external_detector(threshold_ms: float, seconds: float, out: Path) -> subprocess.Popen:
    code = (f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); from bench_stalls import detect_for; "
            f"open({str(out)!r}, 'w').write(json.dumps(detect_for({int(threshold_ms * 1e6)}, {seconds})))")
    return subprocess.Popen([sys.executable, "-c", code])


def dumped_stacks(text: str, names: dict[int, str]) -> dict[int, list[list[tuple[str, str]]]]:
    """The faulthandler dumps written during each stall (by its end stamp), each as
    [(thread name, innermost frames)]."""
    out: dict[int, list[list[tuple[str, str]]]] = {}
    for during, end_ns in re.findall(r"(.*?)== stall ended (\d+)\n", text, flags=re.S):
        out[int(end_ns)] = _dumps(during, names)
    return out


def _dumps(text: str, names: dict[int, str]) -> list[list[tuple[str, str]]]:
    dumps = []
    for block in re.split(r"Timeout \([0-9:.]+\)!\n", text)[1:]:
        threads = []
        for part in re.split(r"\n(?=(?:Current thread|Thread) 0x)", block.strip()):
            head, _, frames = part.partition("\n")
            ident = int(re.search(r"0x([0-9a-f]+)", head).group(1), 16)
            lines = [ln.strip() for ln in frames.splitlines() if ln.strip().startswith("File")]
            where = " <- ".join(re.sub(r'File "(?:.*/)?([^"]+)", line (\d+) in (\S+)', r"\3 (\1:\2)", ln) for ln in lines[:4])
            threads.append((names.get(ident, hex(ident)), where))
        dumps.append(threads)
    return dumps


def run(scenario: str, seconds: float, threshold_ms: float, dump_after_ms: float | None, workdir: Path) -> dict:
    from gta_app.config import load_config
    from gta_app.runtime.session import RunOptions

    chosen = SCENARIOS[scenario]
    config = load_config(None, {"viewer.sink": "none", "policy.torch_threads": chosen.torch_threads,
                                "control.gil_switch_interval_s": chosen.switch_interval_s,
                                "control.realtime_priority": chosen.realtime_priority})
    options = RunOptions(task=TASK, source="sim", duration_s=seconds, record=True,
                         record_path=workdir / "stalls.mcap", viewer="none")
    probe, gc_pauses = Probe(), GcPauses()
    dump_path = workdir / "stacks.txt"
    external_out = workdir / "external.json"
    names: dict[int, str] = {}
    with open(dump_path, "w") as dump_file, open(os.devnull) as stdin:
        session = probed_session(config, options, probe, chosen, stdin, io.StringIO())
        detector = StallDetector(threshold_ms, dump_after_ms, dump_file)
        stop = threading.Event()
        resumer(probe, stop)
        started = time.time_ns()
        external = external_detector(threshold_ms, seconds + 25, external_out)
        detector.start()

        def remember_names() -> None:
            while not stop.wait(1.0):
                names.update({t.ident: t.name for t in threading.enumerate() if t.ident})

        threading.Thread(target=remember_names, daemon=True).start()
        code = session.run()
        stop.set()
        detector.stop()
    external.wait(timeout=60)
    outside = json.loads(external_out.read_text()) if external_out.exists() else []
    start, end = probe.window_start_ns, probe.window_end_ns
    stalls = [s for s in detector.stalls if start <= s["end_ns"] <= end]
    stacks = dumped_stacks(dump_path.read_text(), names)
    for s in stalls:
        s["stacks"] = stacks.get(s["end_ns"], [])
        s["at_s"] = round((s["end_ns"] - start) / 1e9, 3)
        s["gc_ms"] = [round(d / 1e6, 1) for t, g, d in gc_pauses.pauses
                      if s["end_ns"] - s["late_ms"] * 1e6 - 5e6 <= t <= s["end_ns"]]
        s["external_ms"] = [round(l / 1e6, 1) for t, l in outside
                            if abs(t - s["end_ns"]) < max(s["late_ms"] * 1e6, 20e6)]
    trips = [(round((t - start) / 1e9, 2), kind, msg[:90]) for t, kind, msg in probe.events
             if kind in ("watchdog", "fault") and start <= t <= end]
    return {
        "exit_code": code, "window_s": (end - start) / 1e9, "load_average": os.getloadavg(),
        "stalls": stalls, "external_stalls_in_window": sum(1 for t, _ in outside if start <= t <= end),
        "external_max_ms": max((l / 1e6 for t, l in outside if start <= t <= end), default=0.0),
        "gc": gc_pauses.summary(start, end), "trips": trips,
        "gc_threshold": gc.get_threshold(), "gc_frozen": gc.get_freeze_count(),
        "stacks_raw": dump_path.read_text(),
        "process_cpu_s": time.process_time(), "since_start_s": (time.time_ns() - started) / 1e9,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="busy", choices=list(SCENARIOS),
                        help="as in bench_run.py: idle (workers not started), busy (the setup as it ships), busy-nort, ...")
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--threshold-ms", type=float, default=20.0, help="a wake-up this late is a stall")
    parser.add_argument("--stacks", action="store_true", help="write every thread's stack during long stalls (see above)")
    parser.add_argument("--dump-after-ms", type=float, default=60.0, help="with --stacks: this far into a stall")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        result = run(args.scenario, args.seconds, args.threshold_ms, args.dump_after_ms if args.stacks else None, Path(tmp))
    load = ", ".join(f"{x:.1f}" for x in result["load_average"])
    print(f"{args.scenario}: window {result['window_s']:.1f} s, load average {load}, exit {result['exit_code']}, "
          f"process CPU {result['process_cpu_s']:.1f} s in {result['since_start_s']:.1f} s")
    print(f"gc in window: {result['gc']}; thresholds {result['gc_threshold']}, frozen {result['gc_frozen']}")
    print(f"stalls over {args.threshold_ms:g} ms seen by our process: {len(result['stalls'])}; by the separate "
          f"process: {result['external_stalls_in_window']} (max {result['external_max_ms']:.1f} ms)")
    stalls = result["stalls"]
    if stalls:
        ran = np.array([s["process_cpu_ms"] / s["late_ms"] for s in stalls])
        late = np.array([s["late_ms"] for s in stalls])
        print(f"  length p50 {np.median(late):.1f} ms, max {late.max():.1f} ms; process CPU over the stall / its length: "
              f"p50 {np.median(ran):.2f}, max {ran.max():.2f}; stalls the process ran under half of: {(ran < 0.5).sum()}, "
              f"ran for 90 % or more of (our threads running, the detector waiting for the lock): {(ran >= 0.9).sum()}; "
              f"seen by the separate process too: {sum(bool(s['external_ms']) for s in stalls)}; "
              f"with a collection in it: {sum(bool(s['gc_ms']) for s in stalls)} (longest {max((max(s['gc_ms'], default=0) for s in stalls)):.1f} ms)")
    for s in result["stalls"]:
        print(f"  {s['at_s']:7.3f} s  {s['late_ms']:6.1f} ms  process cpu {s['process_cpu_ms']:6.1f} ms  "
              f"threads {s['threads_cpu_ms']}  gc {s['gc_ms']}  separate process {s['external_ms']}")
        for dump in s["stacks"]:  # threads not waiting, as they stood mid-stall
            for name, where in dump:
                if where and not IDLE.match(where) and not name.startswith("stall-detector"):
                    print(f"      {name[:24]:24s} {where}")
            print("      --")
    for trip in result["trips"]:
        print(f"  trip {trip}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
