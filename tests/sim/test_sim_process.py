"""The simulated hardware's own process: it stops with the app on every exit path, a SIGKILL
of the app included, an app whose hardware died hears a silent bus and says why, and the
threads that keep the arm's deadlines run at the control loop's real-time priority."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import psutil
import pytest
from polling import wait_until

from drivers.sim.layout import fixed_layout
from gta_app.config import load_config
from gta_app.runtime.cell import sim_cell
from gta_app.scene import scene_objects
from gta_core.realtime import request_fifo

CONFIG = load_config()


def hardware_children(pid: int) -> list[psutil.Process]:
    try:
        children = psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []
    return [p for p in children if "drivers.sim.process" in " ".join(p.cmdline())]


def test_a_sigkilled_app_leaves_no_simulated_hardware_behind() -> None:
    app = subprocess.Popen(
        [sys.executable, "-m", "gta_app", "run", "--sim", "--tiny", "--task", "pick the red cup", "--no-record",
         "--duration", "120"],
        stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        children = wait_until(lambda: app.poll() is None and hardware_children(app.pid), timeout=60.0)
        assert children and len(children) == 1, "the app never started its simulated hardware"
        hardware = children[0]
        app.send_signal(signal.SIGKILL)
        app.wait(5.0)
        gone, alive = psutil.wait_procs([hardware], timeout=10.0)
        assert not alive, f"the simulated hardware (pid {hardware.pid}) outlived the killed app"
    finally:
        if app.poll() is None:
            app.kill()
            app.wait()


def test_hardware_that_dies_is_a_silent_bus_and_the_cell_says_why() -> None:
    cell = sim_cell(CONFIG, seed=0, layout=fixed_layout(scene_objects(CONFIG)))
    cell.start()
    try:
        assert cell.ended() is None and wait_until(lambda: cell.arm.state() is not None)
        assert cell.sim is not None and cell.sim.pid is not None
        os.kill(cell.sim.pid, signal.SIGKILL)
        assert wait_until(lambda: cell.ended() is not None, timeout=5.0)
        why, failed = cell.ended()
        assert failed and why.startswith("the simulated hardware process exited (code -9)")
        time.sleep(0.1)
        assert "bus_silent" in cell.arm.state().faults  # the driver sees what a dead arm looks like
        with pytest.raises(RuntimeError, match="the simulated hardware is not running"):
            cell.sim.update()
    finally:
        cell.stop()


def fifo_priority(tid: int) -> int | None:
    """The SCHED_FIFO priority of thread `tid`, or None when it runs at another policy."""
    try:
        if os.sched_getscheduler(tid) != os.SCHED_FIFO:
            return None
        return os.sched_getparam(tid).sched_priority
    except (ProcessLookupError, PermissionError):  # a thread that ended meanwhile
        return None


def test_the_firmware_the_bus_and_the_arms_reader_run_at_the_loops_real_time_priority() -> None:
    """Only the threads that keep the arm's deadlines: the renderers and the app's other threads stay as they were."""
    granted: list[str | None] = []
    probe = threading.Thread(target=lambda: granted.append(request_fifo(1)))
    probe.start()
    probe.join()
    if granted[0] is not None:
        pytest.skip(granted[0])
    priority = CONFIG.control.realtime_priority
    cell = sim_cell(CONFIG, seed=0, layout=fixed_layout(scene_objects(CONFIG)))
    cell.start()
    try:
        assert wait_until(lambda: cell.arm.state() is not None)
        assert cell.sim is not None and cell.sim.pid is not None
        child = {int(tid): fifo_priority(int(tid)) for tid in os.listdir(f"/proc/{cell.sim.pid}/task")}
        ours = {t.name: fifo_priority(t.native_id) for t in threading.enumerate() if t.native_id is not None}
    finally:
        cell.stop()
    assert sorted(p for p in child.values() if p is not None) == [priority, priority]  # the firmware and the bus
    assert len(child) > 2 + len(CONFIG.cameras)  # the cameras' renderers (and the rest) are not among them
    readers = [name for name in ours if name.startswith("Notifier")]
    assert len(readers) == 1 and ours[readers[0]] == priority
    assert [name for name, p in ours.items() if p is not None] == readers
