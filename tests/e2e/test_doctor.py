"""`gta-app doctor` reports what is there, flags what is wrong, and changes nothing."""

from pathlib import Path

import pytest
from typer.testing import CliRunner

from gta_app.cli import app
from gta_app.config import SIM_SETUP
from gta_app.doctor import can_interfaces


def fake_netdev(root: Path, name: str, type_: str, state: str, bitrate: str | None = None) -> None:
    dev = root / name
    dev.mkdir(parents=True)
    (dev / "type").write_text(type_ + "\n")
    (dev / "operstate").write_text(state + "\n")
    if bitrate:
        (dev / "can_bittiming").mkdir()
        (dev / "can_bittiming" / "bitrate").write_text(bitrate + "\n")


def test_can_interfaces_read_from_sysfs(tmp_path):
    fake_netdev(tmp_path, "can0", "280", "up", "1000000")
    fake_netdev(tmp_path, "can1", "280", "down")
    fake_netdev(tmp_path, "eth0", "1", "up")
    found = {f.item: f for f in can_interfaces(tmp_path)}
    assert set(found) == {"can0", "can1"}
    assert found["can0"].ok and "bitrate 1000000" in found["can0"].detail
    assert not found["can1"].ok and "sudo ip link set can1" in found["can1"].detail


def test_no_can_interface_is_not_a_problem(tmp_path):
    (only,) = can_interfaces(tmp_path)
    assert only.ok and "none found" in only.detail


def test_doctor_runs_on_this_machine():
    result = CliRunner().invoke(app, ["doctor"])
    assert result.exit_code == 0, result.output
    assert "torch" in result.output and "realsense" in result.output and "valid" in result.output


def test_doctor_flags_a_bad_config(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[control]\nrate_hz = 'fast'\n")
    result = CliRunner().invoke(app, ["doctor", "--config", str(bad)])
    assert result.exit_code == 1
    assert "problem" in result.output


@pytest.mark.parametrize(("line", "unsafe"), [("feedback_s = 0.05", "feedback_s = 1e9"),
                                              ("max_gripper_step_m = 0.001", "max_gripper_step_m = nan")])
def test_doctor_uses_the_safety_validation(tmp_path, line, unsafe):
    setup = tmp_path / "unsafe.toml"
    text = SIM_SETUP.read_text()
    assert line in text
    setup.write_text(text.replace(line, unsafe))
    result = CliRunner().invoke(app, ["doctor", "--config", str(setup)])
    assert result.exit_code == 1
    assert "problem" in result.output and "valid:" not in result.output
