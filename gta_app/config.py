"""Typed configuration of one cell: a TOML setup file plus command-line overrides.

Everything is validated before anything starts. A bad file gets one message that names the
file, the key and what was expected (`ConfigError`); the CLI turns it into exit code 2.
Unknown keys are errors too: a typo must never silently fall back to a default, and so are
values that would switch a protection off (a zero step limit, a NaN anywhere, a watchdog too
slow to protect the arm).
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from drivers.camera_model import camera_model_from_table
from drivers.piper.kinematics import GRIPPER_MAX_M, JOINT_LOWER_RAD, JOINT_UPPER_RAD, MAX_JOINT_SPEED_RAD_S
from gta_app.hints import set_hint
from gta_core.names import CAMERA_ROLES

SETUPS_DIR = Path(__file__).resolve().parent.parent / "calibration" / "setups"
SIM_SETUP = SETUPS_DIR / "sim.toml"
REASONING_S_MAX = 10.0  # the slowest reasoning watchdog that still protects the arm (WatchdogConfig)

Vec2 = Annotated[tuple[float, float], Field()]
Vec3 = Annotated[tuple[float, float, float], Field()]
Vec6 = Annotated[tuple[float, float, float, float, float, float], Field()]
Positive = Annotated[float, Field(gt=0)]
PositiveVec6 = tuple[Positive, Positive, Positive, Positive, Positive, Positive]
Device = Annotated[str, Field(pattern=r"^(cpu|cuda(:[0-9]+)?)$")]


class ConfigError(ValueError):
    """A configuration problem, phrased for the user: file, key, what was expected."""


class Section(BaseModel):
    # NaN and infinity are refused in every number: a NaN limit compares false with
    # everything, so it would silently let any step through.
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class ArmConfig(Section):
    driver: Literal["sim", "piper", "replay"] = "sim"
    interface: str = "socketcan"
    channel: str = "can0"
    speed_percent: Annotated[int, Field(ge=1, le=100)] = 100
    gripper_effort_nm: Annotated[float, Field(ge=0.0, le=5.0)] = 1.0
    connect_timeout_s: Positive = 5.0
    fk_variant: Literal["2deg", "legacy"] = "2deg"


class LimitsConfig(Section):
    """Software limits, never wider than the hardware's (piper_can.md)."""

    joint_lower_rad: Vec6 = tuple(JOINT_LOWER_RAD)
    joint_upper_rad: Vec6 = tuple(JOINT_UPPER_RAD)
    gripper_max_m: Annotated[float, Field(gt=0.0, le=0.1)] = GRIPPER_MAX_M
    max_velocity_rad_s: Vec6 = (1.5,) * 6
    max_gripper_velocity_m_s: Positive = 0.1
    max_step_rad: PositiveVec6 = (0.01,) * 6  # per control tick, on top of the velocity limit
    max_gripper_step_m: Positive = 0.001

    @model_validator(mode="after")
    def _within_hardware(self) -> LimitsConfig:
        for i, (lo, hi) in enumerate(zip(self.joint_lower_rad, self.joint_upper_rad, strict=True)):
            if not lo < hi:
                raise ValueError(f"joint{i + 1}: lower limit {lo} must be below upper limit {hi}")
            if lo < JOINT_LOWER_RAD[i] - 1e-9 or hi > JOINT_UPPER_RAD[i] + 1e-9:
                raise ValueError(
                    f"joint{i + 1}: [{lo}, {hi}] rad is wider than the arm's range "
                    f"[{JOINT_LOWER_RAD[i]}, {JOINT_UPPER_RAD[i]}] rad"
                )
        for i, v in enumerate(self.max_velocity_rad_s):
            if not 0.0 < v <= MAX_JOINT_SPEED_RAD_S:
                raise ValueError(f"max_velocity_rad_s[{i}] = {v}: expected 0 < v <= {MAX_JOINT_SPEED_RAD_S}")
        return self


class ControlConfig(Section):
    rate_hz: Annotated[float, Field(ge=10.0, le=1000.0)] = 200.0
    blend_s: Annotated[float, Field(ge=0.0, le=2.0)] = 0.25
    ease_in_s: Annotated[float, Field(ge=0.0, le=10.0)] = 2.0
    # How long a chunk is executed before a newer one replaces it (a new epoch's at once): its
    # execution horizon. 0: every chunk as soon as it arrives.
    execute_s: Annotated[float, Field(ge=0.0, le=3.0)] = 0.0
    # Over how long each chunk's start is pulled onto the arm state it was planned from
    # (runtime/anchoring.py). 0: chunks run as the policy wrote them.
    anchor_s: Annotated[float, Field(ge=0.0, le=3.0)] = 0.0
    gil_switch_interval_s: Annotated[float, Field(gt=0.0, le=0.005)] = 0.0005
    # SCHED_FIFO priority of the control thread and of the arm's feedback reader, and on the
    # simulated cell of its firmware and bus (needs CAP_SYS_NICE or an rtprio limit; when
    # refused, the loop says so and they run at normal priority). 0: never ask.
    realtime_priority: Annotated[int, Field(ge=0, le=99)] = 10

    @property
    def fifo_priority(self) -> int | None:
        """The SCHED_FIFO priority those threads ask for; None: they never ask."""
        return self.realtime_priority or None


class WatchdogConfig(Section):
    """Hold the arm when a source is older than its limit. Each limit has a ceiling beyond
    which the watchdog no longer protects anything:

    - feedback_s <= 1 s: the Piper reports its joints at 200 Hz, so a second of silence is
      200 lost reports, a dead bus or arm and never jitter; in that second a joint at the
      firmware speed limit (3 rad/s) moves 3 rad unobserved.
    - frame_s <= 1 s: the slowest camera mode streams at 6 fps; a frame a second old shows a
      scene the arm has already changed, at the joint velocity limit by up to 1.5 rad.
    - chunk_s <= 3.33 s: the longest action chunk (the joint action space's) plans 3.33 s of
      motion; past its end the arm runs on no plan at all, so a later limit guards nothing.
    - reasoning_s <= 10 s: the reasoning locates the object in the primary image; one older
      than a whole pick-and-place demonstration (about 10 s) points where the object was
      before the arm moved it.
    """

    feedback_s: Annotated[float, Field(gt=0, le=1.0)] = 0.05
    frame_s: Annotated[float, Field(gt=0, le=1.0)] = 0.2
    reasoning_s: Annotated[float, Field(gt=0, le=REASONING_S_MAX)] = 2.0
    chunk_s: Annotated[float, Field(gt=0, le=3.33)] = 1.0


class CalibrationConfig(Section):
    parent: Literal["base", "flange"]
    fx: Positive
    fy: Positive
    cx: float
    cy: float
    distortion_model: str = "plumb_bob"
    distortion: tuple[float, ...] = ()
    translation_m: Vec3
    rotation_xyzw: tuple[float, float, float, float]
    calibrated: str | None = None
    residual_mm: float | None = None
    residual_deg: float | None = None

    @model_validator(mode="after")
    def _unit_quaternion(self) -> CalibrationConfig:
        norm = sum(c * c for c in self.rotation_xyzw) ** 0.5
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"rotation_xyzw must be a unit quaternion, its norm is {norm:.4f}")
        return self


class CameraConfig(Section):
    driver: Literal["sim", "realsense", "replay"] = "sim"
    serial: str = ""
    width: Annotated[int, Field(gt=0)] = 640
    height: Annotated[int, Field(gt=0)] = 480
    fps: Annotated[int, Field(gt=0, le=90)] = 30
    calibration: CalibrationConfig


class PolicyConfig(Section):
    checkpoint: Path | None = None
    base_model: Path | None = None
    reasoner_device: Device = "cpu"
    actor_device: Device = "cpu"
    dtype: Literal["auto", "float32", "bfloat16", "float16"] = "auto"
    flow_steps: Annotated[int, Field(ge=1, le=100)] = 10
    seed: int = 0
    speculative: bool = True
    # Robot domain of a domain-aware head (use_soft_prompt / use_hetero_proj checkpoints).
    domain_id: Annotated[int, Field(ge=0)] | None = None
    # (width, height) every view is resized to, and the filter; by default what the
    # checkpoint records (resize_short_side, bilinear), else frames as captured.
    image_size: tuple[Annotated[int, Field(gt=0)], Annotated[int, Field(gt=0)]] | None = None
    image_filter: Literal["bilinear", "lanczos", "bicubic", "nearest"] | None = None
    # On a CUDA device each worker captures its steps as CUDA graphs while warming up (static KV
    # cache, compiled decode and verification passes, one graph for the denoising loop); a failed
    # capture falls back to eager with an event. Unused on a CPU.
    cuda_graphs: bool = True
    # Per worker. On a CPU the two workers share the cores with the control, CAN and camera
    # threads: more torch threads than cores starve those and trip the watchdogs.
    torch_threads: Annotated[int, Field(ge=1)] | None = 1


class RecordingConfig(Section):
    directory: Path = Path("recordings")
    jpeg_quality: Annotated[int, Field(ge=10, le=100)] = 85
    flush_interval_s: Annotated[float, Field(gt=0.0, le=10.0)] = 1.0
    queue_size: Annotated[int, Field(ge=64)] = 8192


class ViewerConfig(Section):
    sink: str = "none"


Probability = Annotated[float, Field(ge=0.0, le=1.0)]
Channel = Annotated[int, Field(ge=0, le=255)]
Interval = tuple[float, float]


class SceneObjectConfig(Section):
    name: str
    shape: Literal["cup", "block"]
    color_rgb: tuple[Channel, Channel, Channel]
    position_m: Vec2  # where it stands in the fixed layout (a setup without [scene.random])
    size_m: tuple[Positive, Positive]  # (diameter or width, height)
    # Chance that a drawn layout contains this object ([scene.random]); 1: always there.
    presence: Probability = 1.0


class SceneRandomConfig(Section):
    """The distribution seeded layouts are drawn from (drivers/sim/layout.py)."""

    area_x_m: Interval  # where object footprints may stand: inside the arm's reach
    area_y_m: Interval
    min_gap_m: Annotated[float, Field(ge=0.0)] = 0.04  # between footprints: room for open fingers
    block_yaw_deg: Annotated[float, Field(ge=0.0, le=180.0)] = 45.0  # blocks turn by up to +-this
    table_rgb_jitter: Annotated[int, Field(ge=0, le=128)] = 0  # per channel, +-
    ambient_jitter: Annotated[float, Field(ge=0.0, le=0.4)] = 0.0  # of the ambient light share, +-
    light_azimuth_jitter_deg: Annotated[float, Field(ge=0.0, le=180.0)] = 0.0
    start_jitter_rad: Annotated[float, Field(ge=0.0, le=0.3)] = 0.0  # per joint around the rest pose, +-

    @model_validator(mode="after")
    def _ordered(self) -> SceneRandomConfig:
        for key in ("area_x_m", "area_y_m"):
            lo, hi = getattr(self, key)
            if not lo < hi:
                raise ValueError(f"{key}: [{lo}, {hi}] must go from low to high")
        return self


class SceneConfig(Section):
    table_height_m: float = 0.0
    objects: tuple[SceneObjectConfig, ...] = ()
    random: SceneRandomConfig | None = None  # absent: every episode uses the fixed layout

    @model_validator(mode="after")
    def _unique_names(self) -> SceneConfig:
        names = [o.name for o in self.objects]
        twice = next((name for name in names if names.count(name) > 1), None)
        if twice is not None:
            raise ValueError(f"two scene objects are named {twice!r}; names must be unique")
        return self


class AppConfig(Section):
    arm: ArmConfig = ArmConfig()
    limits: LimitsConfig = LimitsConfig()
    control: ControlConfig = ControlConfig()
    watchdog: WatchdogConfig = WatchdogConfig()
    cameras: dict[str, CameraConfig]
    policy: PolicyConfig = PolicyConfig()
    recording: RecordingConfig = RecordingConfig()
    viewer: ViewerConfig = ViewerConfig()
    scene: SceneConfig | None = None

    @field_validator("cameras")
    @classmethod
    def _camera_models(cls, cameras: dict[str, CameraConfig]) -> dict[str, CameraConfig]:
        """What only a camera model checks (a lens model's coefficient count, ...) is refused
        here like any bad value, so every setup that validates yields its camera models."""
        for name, camera in cameras.items():
            camera_model_from_table(name, camera.model_dump())
        return cameras

    @model_validator(mode="after")
    def _cameras_present(self) -> AppConfig:
        missing = [name for name in CAMERA_ROLES if name not in self.cameras]
        if missing:
            raise ValueError(f"the setup needs [cameras.primary] and [cameras.wrist]; missing: {', '.join(missing)}")
        wrist = self.cameras["wrist"].calibration.parent
        if wrist != "flange":
            raise ValueError(f"[cameras.wrist.calibration] parent must be 'flange' (eye-in-hand), not {wrist!r}")
        return self


def _key_path(loc: tuple[int | str, ...]) -> str:
    parts: list[str] = []
    for item in loc:
        if isinstance(item, int):
            parts[-1:] = [f"{parts[-1]}[{item}]" if parts else f"[{item}]"]
        else:
            parts.append(item)
    return ".".join(parts)


def _describe(error: ValidationError, source: str, overridden: Iterable[str] = ()) -> str:
    """One line: where the bad value came from (the file, or the --set that replaced it), the
    key, what was expected and what was found."""
    first = error.errors()[0]
    key = _key_path(first["loc"]) or "(top level)"
    dotted = next((d for d in overridden if key == d or key.startswith((f"{d}.", f"{d}["))), None)
    if dotted is None and first["type"] == "extra_forbidden":  # an override such as foo.bar=1 brought the unknown `foo`
        dotted = next((d for d in overridden if d.startswith(f"{key}.")), None)
        key = dotted or key
    where = f"{source}: {key}" if dotted is None else f"--set {key}"
    got = first.get("input")
    got_text = "" if first["type"] in ("missing", "value_error") or isinstance(got, dict) else f", got {got!r}"
    if first["loc"][:1] == ("watchdog",) and first["type"] == "less_than_equal":
        got_text += ": a slower watchdog no longer protects the arm"
    extra = f" (and {error.error_count() - 1} more problem(s))" if error.error_count() > 1 else ""
    message = first["msg"].removeprefix("Value error, ")
    if first["type"] == "extra_forbidden":
        message = "unknown key (check its spelling and section)"
    return f"{where}: {message}{got_text}{extra}"


def _set_dotted(tree: dict[str, Any], dotted: str, value: Any) -> None:
    node = tree
    *parents, leaf = dotted.split(".")
    for part in parents:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"--set {dotted}: {part} is not a section")
        node = child
    node[leaf] = value


def read_toml(path: Path) -> dict[str, Any]:
    """The raw TOML document, with unreadable or malformed files reported by name."""
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset {exc.start}); "
                          "TOML files are UTF-8") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None


def load_config(path: Path | None = None, overrides: Mapping[str, Any] | None = None) -> AppConfig:
    """Load and validate a setup file (default: the simulated cell), then apply overrides.

    Overrides use dotted keys (`{"policy.checkpoint": "/ckpt"}`); values of None are skipped
    so CLI options left unset never mask the file.
    """
    source = path or SIM_SETUP
    tree = read_toml(source)
    applied = {dotted: value for dotted, value in (overrides or {}).items() if value is not None}
    for dotted, value in applied.items():
        _set_dotted(tree, dotted, value)
    try:
        return AppConfig.model_validate(tree)
    except ValidationError as exc:
        raise ConfigError(_describe(exc, str(source), applied)) from None


def parse_override(text: str) -> tuple[str, Any]:
    """`key.path=value` from the command line; the value is read as a TOML value when it is one."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE, e.g. {set_hint('control.rate_hz', 100)}")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.strip(), value
