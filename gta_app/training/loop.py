"""The training loop: a seeded run into DIR, checkpoints in the official layout, resumable.

DIR holds `train.json` (the run's data and settings), `base-model/` (the Qwen3-VL base
files the checkpoints were trained from) and `ckpt-<step>/` directories, each a GTA-VLA
checkpoint written by `save_checkpoint` (config.json, state.json, model.safetensors) plus
`training_state.pt` (optimizer, schedule step, every random generator), so
`Policy.load(DIR/ckpt-N, DIR/base-model)` runs it and `--resume` continues from the
newest one exactly as if the run had not stopped. Under torchrun the same loop runs on every
rank, each computing its share of the global batch (`training.distributed`); rank 0 writes.
"""

from __future__ import annotations

import json
import math
import random
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from transformers import Qwen3VLConfig

from gta_app.policy.checkpoint import LoadedCheckpoint, load_checkpoint, save_checkpoint
from gta_app.policy.tiny import tiny_gtavla_config, tiny_vlm_config, write_tiny_checkpoint
from gta_app.training.data import Samples
from gta_app.training.distributed import Ranks
from gta_app.training.history import HISTORY_FILE, LossHistory
from gta_app.training.objective import Objective, encode
from gta_app.training.patch_truth import PatchTruth

RUN_FILE = "train.json"
RUN_FORMAT = "gta-app-train/1"
STATE_FILE = "training_state.pt"
PATCH_TRUTH_STATE = "patch_truth"  # the probe's weights in the training state (not the checkpoint)
BASE_MODEL = "base-model"
NUM_ACTIONS = tiny_gtavla_config()["num_actions"]  # actions per chunk, over the chunk's 3.33 s
POSITION_SCALE = 0.3  # about a patch embedding's own spread at the 0.02 initialisation


class TrainError(ValueError):
    """A run that cannot start or continue as asked; the message says why."""


@dataclass(frozen=True)
class TrainSettings:
    steps: int = 3000
    batch_size: int = 4
    lr: float = 1e-3
    warmup_steps: int = 100
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    save_every: int = 500
    seed: int = 0
    init: str | None = None  # a checkpoint of another run whose weights this run starts from
    decoded_cot: float = 0.0  # the share of action samples whose head reads the reasoner's own CoT


@dataclass
class Progress:
    """What the loop reports after each step."""

    step: int
    losses: dict[str, float] = field(default_factory=dict)


def small_vlm_config() -> Qwen3VLConfig:
    """The tiny Qwen3-VL widened to 128 (2 layers more) with a standard 0.02 initialisation:
    small enough to learn the simulated cell's CoT on two CPU cores within an hour."""
    config = tiny_vlm_config()
    text = config.text_config
    text.hidden_size, text.intermediate_size, text.num_hidden_layers, text.head_dim = 128, 256, 6, 32
    text.rope_parameters["mrope_section"] = [4, 6, 6]  # sums to head_dim / 2
    text.initializer_range = 0.02
    config.vision_config.out_hidden_size = 128
    return config


def small_gtavla_config(data: Samples, resize_short_side: int | None) -> dict:
    """The checkpoint's config.json: the tiny head at width 128, a context long enough for
    the instruction with guidance, a CoT budget for the byte tokenizer's whole CoT, and the
    data's normalisation and view geometry."""
    return tiny_gtavla_config() | {
        "hidden_size": 128,
        "depth": 4,
        "proj_hidden_size": 192,
        "max_len_seq": 512,
        "cot_max_length": 768,
        "joint_norm_stats": data.joint_norm_stats,
        "resize_short_side": resize_short_side,
        "use_cot_training": data.has_cot,
    }


def lr_at(step: int, settings: TrainSettings) -> float:
    """Linear warm-up, then cosine decay to a tenth."""
    if step < settings.warmup_steps:
        return settings.lr * (step + 1) / settings.warmup_steps
    progress = (step - settings.warmup_steps) / max(1, settings.steps - settings.warmup_steps)
    return settings.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))


def checkpoints(out_dir: Path) -> list[Path]:
    """The run's complete checkpoints, oldest first."""
    found = [p for p in out_dir.glob("ckpt-*") if (p / STATE_FILE).is_file() and p.name[5:].isdigit()]
    return sorted(found, key=lambda p: int(p.name[5:]))


def _run_record(data: Samples, settings: TrainSettings, resize_short_side: int | None) -> dict:
    return {"format": RUN_FORMAT, "data": data.source, "settings": asdict(settings),
            "resize_short_side": resize_short_side}


def check_run_dir(out_dir: Path, data: Samples, settings: TrainSettings,
                  resize_short_side: int | None) -> Path | None:
    """The newest checkpoint of the run `out_dir` holds (None: a new run), refusing a
    directory that holds something else or a run of other data or settings."""
    record = _run_record(data, settings, resize_short_side)
    run_file = out_dir / RUN_FILE
    if not run_file.is_file():
        if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
            raise TrainError(f"{out_dir} is not empty and holds no `gta-app train` run; choose another -o")
        return None
    try:
        previous = json.loads(run_file.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise TrainError(f"{run_file}: unreadable ({exc})") from None
    if previous.get("format") != RUN_FORMAT:
        raise TrainError(f"{out_dir} is not a `gta-app train` directory ({run_file} is something else)")
    changed = [name for key, name in (("data", "DATA"), ("resize_short_side", "--resize-short-side"))
               if previous.get(key) != record[key]]
    before = asdict(TrainSettings()) | previous["settings"]  # a setting newer than the run: its default then
    changed += [f"--{k.replace('_', '-')}" for k, v in record["settings"].items() if k != "steps" and before.get(k) != v]
    if changed:
        raise TrainError(f"{out_dir} holds a run with other {', '.join(changed)}; resume it as it was or "
                         "choose another -o")
    found = checkpoints(out_dir)
    if not found:
        raise TrainError(f"{out_dir} has no complete checkpoint to resume from; remove it or choose another -o")
    return found[-1]


def _start(out_dir: Path, data: Samples, settings: TrainSettings, resize_short_side: int | None,
           device: str, ranks: Ranks) -> tuple[LoadedCheckpoint, int, dict | None]:
    """The model to train, the step it is at and the training state to restore (None: fresh).
    Only rank 0 writes; the others build the seeded initial model in a directory of their own."""
    latest = check_run_dir(out_dir, data, settings, resize_short_side)
    ranks.barrier()  # every rank has judged DIR before rank 0 changes it
    record = _run_record(data, settings, resize_short_side)
    run_file = out_dir / RUN_FILE
    if latest is not None:
        loaded = load_checkpoint(latest, out_dir / BASE_MODEL, reasoner_device=device, actor_device=device)
        state = torch.load(latest / STATE_FILE, weights_only=False)
        if ranks.writer:
            run_file.write_text(json.dumps(record, indent=2) + "\n")  # a longer --steps continues the same run
        return loaded, int(state["step"]), state
    init = None if settings.init is None else _init_checkpoint(Path(settings.init))
    created = not out_dir.exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    staging = out_dir / ".init" if ranks.writer else Path(tempfile.mkdtemp(prefix="gta-train-init-"))
    config = small_gtavla_config(data, resize_short_side)
    checkpoint, base = write_tiny_checkpoint(staging, settings.seed, overrides=config, vlm_config=small_vlm_config())
    if ranks.writer:
        shutil.move(str(base), str(out_dir / BASE_MODEL))
        base = out_dir / BASE_MODEL
    loaded = load_checkpoint(checkpoint, base, reasoner_device=device, actor_device=device)
    sine_position_table(loaded.vlm.model.visual.pos_embed.weight)
    try:
        if init is not None:
            _start_from(loaded, init, base)
    except TrainError:
        shutil.rmtree(staging)
        if ranks.writer:  # a refused start leaves DIR as it found it
            shutil.rmtree(base)
            if created:
                out_dir.rmdir()
        raise
    shutil.rmtree(staging)
    if ranks.writer:
        run_file.write_text(json.dumps(record, indent=2) + "\n")
    return loaded, 0, None


def sine_position_table(table: torch.Tensor, scale: float = POSITION_SCALE) -> None:
    """Start the vision tower's learned position table ([side * side, width]) as a 2D cosine
    map: half the channels cos(pi k (row + 1/2) / side), half the same of the column, k = 1 ..
    width / 4, and the sines beside them. A random table at the usual 0.02 leaves a token's
    column nearly unreadable from its features (a linear probe's error was 1.4 tokens after
    2,500 steps of layout pretraining), and without it the reasoner cannot say where in the
    image the object it attends to is."""
    cells, width = table.shape
    side = math.isqrt(cells)
    if side * side != cells or width % 4:
        raise TrainError(f"the vision tower's position table is {cells}x{width}: not a square grid of 4k channels")
    k = torch.arange(1, width // 4 + 1, dtype=torch.float64)
    centres = (torch.arange(side, dtype=torch.float64) + 0.5) * math.pi / side
    angles = centres[:, None] * k[None]  # [side, width / 4]
    axis = torch.cat([angles.cos(), angles.sin()], dim=1)  # [side, width / 2]
    rows, cols = axis[:, None, :].expand(side, side, -1), axis[None, :, :].expand(side, side, -1)
    with torch.no_grad():
        table.copy_((torch.cat([rows, cols], dim=2).reshape(cells, width) * scale).to(table.dtype))


def _init_checkpoint(init: Path) -> Path:
    """`--init`'s checkpoint, refused unless it is one of a `gta-app train` run."""
    if not (init / "model.safetensors").is_file() or not (init.parent / BASE_MODEL).is_dir():
        raise TrainError(f"--init {init}: not a checkpoint of a `gta-app train` run (DIR/ckpt-N beside DIR/{BASE_MODEL})")
    return init


def _start_from(loaded: LoadedCheckpoint, init: Path, base: Path) -> None:
    """Put the weights of `init` (a checkpoint of another `gta-app train` run, e.g. the CoT-only
    layout stage) into the new run's model; the config stays this run's (its data's statistics)."""
    init_base = init.parent / BASE_MODEL
    if any((init_base / name).read_bytes() != (base / name).read_bytes() for name in ("config.json", "tokenizer.json")):
        raise TrainError(f"--init {init}: its run's base model differs from this run's ({init_base})")
    source = load_checkpoint(init, init_base, reasoner_device=next(loaded.head.parameters()).device.type,
                             actor_device=next(loaded.head.parameters()).device.type)
    try:
        loaded.vlm.load_state_dict(source.vlm.state_dict())
        loaded.head.load_state_dict(source.head.state_dict())
    except RuntimeError as exc:
        raise TrainError(f"--init {init}: its weights do not fit this run's model ({str(exc).splitlines()[0]})") from None


def _patch_truth(loaded: LoadedCheckpoint, data: Samples, state: dict | None, init: str | None) -> PatchTruth | None:
    """The probe of `patch_truth` where the data knows what stands where (None: it does not):
    as the resumed run left it, else `--init`'s run's probe where it trained one for the same
    kinds of object (so the tower's tokens keep the meaning it gave them), else seeded with the run."""
    if not data.kinds:
        return None
    vision = loaded.vlm.config.vision_config
    truth = PatchTruth(vision.out_hidden_size, len(data.kinds), vision.spatial_merge_size)
    truth.to(next(loaded.head.parameters()).device)
    if state is not None:
        if PATCH_TRUTH_STATE not in state:
            raise TrainError("the run's newest checkpoint has no patch-truth probe to resume; it was trained by "
                             "another version: start a new run")
        truth.load_state_dict(state[PATCH_TRUTH_STATE])
    elif init is not None and (Path(init) / STATE_FILE).is_file():
        probe = torch.load(Path(init) / STATE_FILE, weights_only=False).get(PATCH_TRUTH_STATE)
        if probe is not None and all(probe[k].shape == v.shape for k, v in truth.state_dict().items()):
            truth.load_state_dict(probe)
    return truth


def _save(out_dir: Path, loaded: LoadedCheckpoint, step: int, optimizer: torch.optim.Optimizer,
          rng: random.Random, generator: torch.Generator, truth: PatchTruth | None) -> Path:
    """Write ckpt-<step> (the state file last, so a checkpoint with one is complete)."""
    path = save_checkpoint(out_dir / f"ckpt-{step}", loaded.config, loaded.vlm, loaded.head, step=step)
    state = {"step": step, "optimizer": optimizer.state_dict(), "python_rng": rng.getstate(),
             "torch_rng": torch.get_rng_state(), "noise_rng": generator.get_state()}
    if truth is not None:
        state[PATCH_TRUTH_STATE] = truth.state_dict()
    torch.save(state, path / STATE_FILE)
    return path


def train(data: Samples, out_dir: Path, settings: TrainSettings, *, resize_short_side: int | None,
          device: str = "cpu", on_step: Callable[[Progress], None] = lambda progress: None,
          ranks: Ranks = Ranks()) -> Path:
    """Train (or resume) the run in `out_dir` up to `settings.steps`; returns the last checkpoint.
    With several `ranks` (started and checked by the caller) each computes its share of every batch."""
    out_dir = Path(out_dir)
    torch.manual_seed(settings.seed)
    loaded, step, state = _start(out_dir, data, settings, resize_short_side, device, ranks)
    truth = _patch_truth(loaded, data, state, settings.init)
    parameters = [p for module in (loaded.vlm, loaded.head, truth) if module is not None for p in module.parameters()]
    unique = list({id(p): p for p in parameters}.values())  # the tied embedding once
    optimizer = torch.optim.AdamW(unique, lr=settings.lr, weight_decay=settings.weight_decay)
    rng = random.Random(settings.seed)
    generator = torch.Generator().manual_seed(settings.seed)
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
        rng.setstate(state["python_rng"])
        torch.set_rng_state(state["torch_rng"])
        generator.set_state(state["noise_rng"])
    objective = ranks.objective(Objective(loaded, truth=truth, decoded_share=settings.decoded_cot), loaded)
    loaded.vlm.train()
    loaded.head.train()
    last = out_dir / f"ckpt-{step}"
    history = LossHistory(out_dir / HISTORY_FILE, step) if ranks.writer else None
    while step < settings.steps:
        drawn = rng.sample(range(len(data)), min(settings.batch_size, len(data)))
        instructions = [data.instruction(i, rng) for i in drawn]  # every rank the whole batch's: one rng stream
        batch = [encode(loaded, data.sample(i), text) for i, text in ranks.shard(list(zip(drawn, instructions)))]
        for group in optimizer.param_groups:
            group["lr"] = lr_at(step, settings)
        losses = objective(batch, generator)
        optimizer.zero_grad(set_to_none=True)
        ranks.backward(losses["loss"])
        torch.nn.utils.clip_grad_norm_(unique, settings.grad_clip)
        optimizer.step()
        step += 1
        progress = Progress(step, ranks.total(losses))
        on_step(progress)
        if history is not None:
            history.add(step, progress.losses, optimizer.param_groups[0]["lr"])
        if step % settings.save_every == 0 or step == settings.steps:
            last = (_save(out_dir, loaded, step, optimizer, rng, generator, truth) if ranks.writer
                    else out_dir / f"ckpt-{step}")
    return last
