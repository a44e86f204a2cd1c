"""Write tests/golden/reference.json: the public GTA-VLA reference code's answers to the cases
in tests/reference_cases.py, and both round trips of a checkpoint.

    python scripts/reference_goldens.py /path/to/GTA-VLA [--data-pipeline /path/to/data_pipeline]

REFERENCE is a checkout of FutianLabs/GTA-VLA outside this repository that runs next to our
torch and transformers (its `models/` and `datasets/` packages are imported from there). Only
numbers and strings are written. What it records:

- `guidance`: the instruction the reference's `InteractionAugmenter.augment_sample` writes for
  every guidance mode (its random choices forced), at 640x480 and 256x256.
- `models`: for each tiny checkpoint gta-app writes (`reference_cases.MODEL_CASES`), loaded as
  the reference loads a checkpoint directory (`GTAVLA` on the base model, then
  `_load_checkpoint_keep_mismatch`), with the views sized as the checkpoint was trained (the
  data pipeline's bilinear `resize_short_side`, else unresized): prompt ids, the CoT, the
  features and views the head reads, the proprio fed and `generate_actions`' chunk. This is
  the round trip gta-app -> reference: each case also records the tensors that loaded.
- `reference_checkpoint`: a checkpoint the reference writes (`save_pretrained`), its tensor
  names and shapes, and the largest difference between its actions in the reference and in
  gta-app loading the saved directory: the round trip reference -> gta-app.
- `data_pipeline` (with --data-pipeline; mmengine and torchvision from --pipeline-deps): the
  patch grid and pixels the training pipeline makes of an exported frame, with and without
  `resize_short_side`.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests")]

import reference_cases as cases  # noqa: E402

from gta_app.export import dataset_meta  # noqa: E402
from gta_app.policy.tiny import TINY_NORM_STATS, tiny_vlm_config  # noqa: E402

STEPS = 10


def rounded(values: np.ndarray) -> list:
    """Seven significant digits: float32 resolution, a compact file."""
    return np.vectorize(lambda x: float(f"{x:.7g}"))(np.asarray(values, np.float64)).tolist()


def reference_instruction(case: dict[str, Any]) -> str:
    """`augment_sample` with its mode and ratio forced, on an annotation holding the case."""
    from datasets.interaction_augmenter import InteractionAugmenter, InteractionConfig

    w, h = case["image_size"]
    path = np.asarray(case["path"], np.float64)
    annotation = {
        "step_labels": [1] * len(path),
        "subtasks": [{
            "id": 1, "pick_object_clean": case["pick_object"], "place_location": case["place_location"],
            "frame_range": [0, len(path) - 1],
            "gripper_key_status": {"gripper_2d": case["point"], "action_type": "place"},
        }],
        "detections": {"seed_vl": {"image_size": [w, h]}},
        "pick_object_tracking": {"subtask_1": {"boxes": {"0": case["pick_box"], "6": case["place_box"]}}},
    }
    augmenter = InteractionAugmenter(InteractionConfig(enabled=True, aug_ratio=1.0, modes={case["mode"]: 1.0}))
    sample = {"language_instruction": case["task"]}
    instruction, _ = augmenter.augment_sample(sample, annotation, 0, gripper_2d=path, gripper_2d_valid_flag=True)
    return instruction


def base_with_weights(base_dir: Path, out_dir: Path) -> Path:
    """The tiny base model with (random) weights, which `from_pretrained` needs to start from."""
    from transformers import Qwen3VLForConditionalGeneration

    out_dir.mkdir(parents=True, exist_ok=True)
    for item in base_dir.iterdir():
        (out_dir / item.name).write_bytes(item.read_bytes())
    torch.manual_seed(0)
    Qwen3VLForConditionalGeneration(tiny_vlm_config()).save_pretrained(str(out_dir))
    return out_dir


def reference_model(checkpoint_config: dict[str, Any], base_dir: Path):
    from models import GTAVLA, GTAVLAConfig

    config = {k: v for k, v in checkpoint_config.items() if k not in ("model_type", "architectures")}
    config["qwen3_pretrained"] = str(base_dir)
    model = GTAVLA(GTAVLAConfig(**config))
    model.eval()
    return model


def sized(rgb: np.ndarray, config: dict[str, Any]) -> Image.Image:
    image = Image.fromarray(rgb)
    side = config.get("resize_short_side")
    return image.resize((side, side), Image.BILINEAR) if side else image


def reference_answer(model, config: dict[str, Any], base_dir: Path, instruction: str, proprio: np.ndarray,
                     domain: int | None) -> dict[str, Any]:
    """`generate_actions` on the case's frames, recording what the head is fed."""
    from models import build_gtavla_processor

    processor = build_gtavla_processor("qwen3_vl", str(base_dir), num_views=config["num_views"],
                                       use_cot_training=config["use_cot_training"],
                                       cot_max_length=config["cot_max_length"])
    views = lambda primary: [sized(cases.frame(primary).rgb, config), sized(cases.frame("wrist").rgb, config)]
    dual = config["use_dual_frequency"] and not config["use_cot_training"]
    # The reasoning frame, and in dual-frequency mode the newer primary frame the actor sees.
    reasoned = processor(images=[views("primary")], language_instruction=[instruction])
    current = processor(images=[views("current_primary")]) if dual else reasoned
    fed: dict[str, Any] = {}
    forward = model.transformer.forward

    def spy(**kwargs):
        fed.setdefault("kwargs", kwargs)
        return forward(**kwargs)

    model.transformer.forward = spy
    extra = {"vlm_image_input": reasoned["image_input"], "vlm_image_mask": reasoned["image_mask"],
             "vlm_image_grid_thw": reasoned["image_grid_thw"]} if dual else {}
    torch.manual_seed(cases.NOISE_SEED)
    out = model.generate_actions(
        input_ids=reasoned["input_ids"], image_input=current["image_input"], image_mask=current["image_mask"],
        proprio=torch.tensor(proprio, dtype=torch.float32)[None],
        domain_id=torch.tensor([domain if domain is not None else 0]), image_grid_thw=current["image_grid_thw"],
        steps=STEPS, return_cot=True, **extra,
    )
    model.transformer.forward = forward
    actions, cot = out if isinstance(out, tuple) and isinstance(out[1], list) else (out[0] if dual else out, [""])
    kwargs = fed["kwargs"]
    budget = (config["max_len_seq"] - config["num_actions"] - kwargs["aux_visual_inputs"].shape[1]
              - (kwargs["main_visual_inputs"].shape[1] if kwargs.get("main_visual_inputs") is not None else 0))
    features = kwargs["vlm_features"][0, :budget].float().numpy()
    mask = kwargs.get("aux_token_mask")
    return {
        "prompt_ids": reasoned["input_ids"][0].tolist(),
        "cot_text": cot[0] if config["use_cot_training"] else "",
        "feature_tokens": int(features.shape[0]),
        "features_projected": rounded(features @ cases.PROJECTION),
        "aux_tokens": int(kwargs["aux_visual_inputs"].shape[1]),
        "aux_masked_tokens": 0 if mask is None else int((~mask).sum()),
        "main_tokens": 0 if kwargs.get("main_visual_inputs") is None else int(kwargs["main_visual_inputs"].shape[1]),
        "actions": actions[0].float().numpy(),
    }


def model_case(name: str, work: Path) -> dict[str, Any]:
    from models.vla_factory import _load_checkpoint_keep_mismatch

    checkpoint_dir, base_dir = cases.write_case(work / name, name)
    config = json.loads((checkpoint_dir / "config.json").read_text())
    weighted = base_with_weights(base_dir, work / f"{name}-base")
    app = cases.app_answer(checkpoint_dir, base_dir, name)
    model = reference_model(config, weighted)
    loaded, mismatched = _load_checkpoint_keep_mismatch(model, str(checkpoint_dir))
    expected = set(model.state_dict()) - {"vlm.lm_head.weight"}
    answer = reference_answer(model, config, weighted, app.instruction, app.proprio, cases.domain_id(name))
    actions = answer.pop("actions")[:, : app.actions.shape[1]]
    answer |= {
        "instruction": app.instruction,
        "actions": rounded(actions),
        "proprio": rounded(app.proprio),
        "loaded_tensors": loaded,
        "expected_tensors": len(expected),
        "mismatched_tensors": sorted(mismatched),
        "app_max_action_diff": float(np.abs(actions - app.actions).max()),
    }
    print(f"{name}: {loaded}/{len(expected)} tensors, max action diff {answer['app_max_action_diff']:.2e}")
    return answer


def reference_checkpoint(work: Path) -> dict[str, Any]:
    """A checkpoint the reference writes, and gta-app's actions from it."""
    from safetensors import safe_open

    name = "joint_cot"
    _, base_dir = cases.write_case(work / "writer", name)
    config = json.loads((work / "writer" / "ckpt-0" / "config.json").read_text())
    weighted = base_with_weights(base_dir, work / "writer-base")
    torch.manual_seed(cases.WEIGHT_SEED + 1)
    model = reference_model(config, weighted)
    saved = work / "reference-ckpt"
    model.save_pretrained(str(saved), safe_serialization=True)
    app = cases.app_answer(saved, base_dir, name)
    answer = reference_answer(model, config, weighted, app.instruction, app.proprio, None)
    actions = answer["actions"][:, : app.actions.shape[1]]
    shapes = {}
    for path in sorted(saved.glob("*.safetensors")):
        with safe_open(str(path), framework="pt") as handle:
            shapes |= {k: list(handle.get_slice(k).get_shape()) for k in handle.keys()}
    diff = float(np.abs(actions - app.actions).max())
    print(f"reference-written checkpoint: {len(shapes)} tensors, max action diff in gta-app {diff:.2e}")
    saved_config = json.loads((saved / "config.json").read_text())
    saved_config["qwen3_pretrained"] = config["qwen3_pretrained"]  # not the temporary base directory
    return {"config": saved_config, "tensor_shapes": shapes,
            "app_max_action_diff": diff, "app_cot_equal": app.cot_text == answer["cot_text"]}


def data_pipeline_grids(pipeline: Path, deps: Path | None, work: Path) -> dict[str, Any]:
    """The training pipeline's patch grid of one exported-size frame, per meta geometry.

    `deps` goes on the path only now, after transformers has chosen its PIL image processor."""
    import h5py

    for module in [m for m in sys.modules if m.split(".")[0] in ("datasets", "models")]:
        del sys.modules[module]  # the modelling code's packages of these names, not the pipeline's
    sys.path[:0] = [str(pipeline)] + ([str(deps)] if deps else [])
    import tvshim  # noqa: F401  (torchvision's Python parts under CPU torch)
    from transformers import AutoImageProcessor

    from datasets.dataset import InfiniteDataReader

    _, base_dir = cases.write_case(work / "pipeline", "joint")
    rgb = cases.frame("primary").rgb
    episode = work / "episode.h5"  # the export's layout; the handler samples frames before the last 100
    with h5py.File(episode, "w") as f:
        f["joint_states"] = np.tile(np.linspace(0, 20, 120)[:, None], (1, 7)) * [1, 1, 1, 1, 1, 1, 0.003]
        f["observation/agentview_rgb"] = np.repeat(rgb[None], 120, 0)
        f["observation/eye_in_hand_rgb"] = np.repeat(rgb[None], 120, 0)
        f.attrs["instruction"] = cases.TASK
    processor = AutoImageProcessor.from_pretrained(str(base_dir))
    grids = {}
    for label, side in (("unresized", None), ("resize_short_side_256", 256)):
        meta = dataset_meta([episode], TINY_NORM_STATS, side)  # what `gta-app export` writes
        meta_path = work / f"meta-{label}.json"
        meta_path.write_text(json.dumps(meta))
        random.seed(0)
        reader = InfiniteDataReader(str(meta_path), num_actions=8, training=False, action_mode="joint",
                                    image_processor=processor, model_config={"num_views": 2})
        sample = next(iter(reader))
        grids[label] = {"grid_thw": sample["image_grid_thw"][0].tolist(),
                        "pixel_sum": float(sample["image_input"][0].double().sum()),
                        "pixel_abs_sum": float(sample["image_input"][0].double().abs().sum())}
    return grids


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("reference", type=Path, help="checkout of FutianLabs/GTA-VLA (outside this repository)")
    parser.add_argument("--data-pipeline", type=Path, help="the reference's training data pipeline")
    parser.add_argument("--pipeline-deps", type=Path, help="where mmengine and torchvision are installed (pip --target)")
    parser.add_argument("--out", type=Path, default=cases.GOLDEN_PATH)
    args = parser.parse_args()
    reference = args.reference.resolve()
    if REPO in reference.parents or reference == REPO:
        parser.error("the reference checkout must live outside this repository")
    sys.path.insert(0, str(reference))
    torch.set_num_threads(1)
    golden: dict[str, Any] = {"steps": STEPS}
    golden["guidance"] = {name: {"case": case, "instruction": reference_instruction(case)}
                          for name, case in cases.guidance_cases().items()}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        golden["models"] = {name: model_case(name, work) for name in cases.MODEL_CASES}
        golden["reference_checkpoint"] = reference_checkpoint(work)
        if args.data_pipeline:
            golden["data_pipeline"] = data_pipeline_grids(args.data_pipeline.resolve(), args.pipeline_deps, work)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(golden, separators=(",", ":")) + "\n")
    print(f"wrote {args.out} ({args.out.stat().st_size // 1024} KiB)")


if __name__ == "__main__":
    main()
