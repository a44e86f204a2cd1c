"""`gta-app calibrate` end to end on the simulated cell, and its refusals."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from typer.testing import CliRunner

from calibration.handeye import rotation_angle_deg
from gta_app.cli import app
from gta_app.config import SIM_SETUP, load_config
from gta_app.runtime.devices import camera_models

FAST = ["--sim", "--yes", "--views", "6", "--max-speed", "1.5"]


def run(*args: str):
    return CliRunner().invoke(app, ["calibrate", *args])


@pytest.mark.parametrize(("camera", "in_place"), [("primary", False), ("wrist", True)])
def test_calibrates_the_simulated_camera_within_tolerance(camera, in_place, tmp_path) -> None:
    """The primary camera into a new copy (--output), the wrist camera into a given setup (--config)."""
    written = tmp_path / "cell.toml"
    if in_place:
        written.write_text(SIM_SETUP.read_text())
        result = run("--camera", camera, *FAST, "--config", str(written))
    else:
        result = run("--camera", camera, *FAST, "--output", str(written))
    assert result.exit_code == 0, result.output
    for i in range(1, 7):
        assert f"view {i}: board seen" in result.output
    assert f"wrote [cameras.{camera}.calibration] to {written}" in result.output
    truth = camera_models(load_config(SIM_SETUP))[camera]
    found = camera_models(load_config(written))[camera]
    delta = np.linalg.inv(truth.T_parent_camera) @ found.T_parent_camera
    assert 1000.0 * np.linalg.norm(delta[:3, 3]) < 2.0
    assert rotation_angle_deg(delta[:3, :3]) < 0.5
    assert found.calibrated is not None and found.calibrated.endswith("Z")
    assert 0.0 < found.residual_mm < 1.0 and 0.0 < found.residual_deg < 0.5
    # Everything but this camera's pose and provenance is as it was, comments included.
    text = written.read_text()
    assert all(line in text.splitlines() for line in SIM_SETUP.read_text().splitlines() if line.startswith("#"))
    before, after = tomllib.loads(SIM_SETUP.read_text()), tomllib.loads(text)
    for key in ("calibrated", "residual_mm", "residual_deg", "translation_m", "rotation_xyzw"):
        after["cameras"][camera]["calibration"].pop(key, None)
        before["cameras"][camera]["calibration"].pop(key, None)
    assert after == before


def test_refuses_to_overwrite_the_shipped_setup() -> None:
    before = SIM_SETUP.read_bytes()
    result = run("--camera", "wrist", *FAST)
    assert result.exit_code == 2
    assert "is not overwritten: pass --output PATH" in result.output
    assert SIM_SETUP.read_bytes() == before


def test_refuses_an_existing_output(tmp_path) -> None:
    output = tmp_path / "mine.toml"
    output.write_text("# my notes\n")
    result = run("--camera", "wrist", *FAST, "--output", str(output))
    assert result.exit_code == 2
    assert f"--output {output} exists; pass --config {output}" in result.output
    assert output.read_text() == "# my notes\n"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--camera", "side"], "--camera 'side': the setup has cameras primary, wrist"),
        (["--camera", "wrist", "--poses", "teach"], "--poses teach needs a person moving the real arm"),
        (["--camera", "wrist", "--poses", "random"], "--poses 'random': use auto or teach"),
        (["--camera", "wrist", "--squares", "7by5"], "--squares '7by5': expected e.g. 7x5"),
        (["--camera", "wrist", "--marker-mm", "40"], "board: marker size 40.0 mm must be positive and smaller"),
        (["--camera", "wrist", "--dictionary", "DICT_4X4_5"], "unknown ArUco dictionary 'DICT_4X4_5'"),
    ],
)
def test_bad_options_exit_2_with_the_reason(args, message, tmp_path) -> None:
    output = tmp_path / "out.toml"
    result = run(*args, "--sim", "--yes", "--output", str(output))
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert not output.exists()


def test_board_image_is_written_without_a_setup(tmp_path) -> None:
    image = tmp_path / "board.png"
    result = run("--board-image", str(image), "--squares", "6x4", "--square-mm", "40", "--marker-mm", "30")
    assert result.exit_code == 0, result.output
    assert f"wrote {image}: 6 x 4 squares of 40 mm, 30 mm DICT_4X4_50 markers" in result.output
    assert image.stat().st_size > 0


def test_hardware_setup_with_a_silent_arm_exits_1_and_writes_nothing(tmp_path) -> None:
    import tomlkit

    document = tomlkit.parse(SIM_SETUP.read_text())
    document["arm"]["driver"] = "piper"
    document["arm"]["interface"] = "virtual"
    document["arm"]["channel"] = f"calibrate-silent-{id(tmp_path)}"
    document["arm"]["connect_timeout_s"] = 0.3
    for camera in ("primary", "wrist"):
        document["cameras"][camera]["driver"] = "realsense"
        document["cameras"][camera]["serial"] = "000000000000"
    setup = tmp_path / "hardware.toml"
    setup.write_text(tomlkit.dumps(document))
    before = setup.read_text()
    result = run("--camera", "wrist", "--config", str(setup), "--yes")
    assert result.exit_code == 3, result.output
    assert "no feedback from the Piper on virtual:calibrate-silent-" in result.output
    assert setup.read_text() == before
