"""A training run's curve: for each checkpoint, the CoT loss around its step and the offline
grounding figures (`gta-app eval --offline`) on seeds no training used; beside them, in the
same run, the baseline checkpoint (default: the shipped simulated-cell one).

    .venv/bin/python bench/training_curve.py RUN_DIR [--episodes 40] [--seed 0] [--every 1] [--baseline CKPT]

Prints a markdown table (step, mean CoT loss over the 100 steps up to it, pick-box IoU median,
share >= 0.5, guidance followed per kind, median thought time) and writes it as JSON beside
the run (`RUN_DIR/offline-curve.json`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from gta_app.cli import load_setup
from gta_app.eval.evaluation import load_models
from gta_app.eval.offline import OFFLINE_KINDS, offline_check, offline_summary
from gta_app.sim_policy import BASE_MODEL, CHECKPOINT
from gta_app.training.history import HISTORY_FILE
from gta_app.training.loop import BASE_MODEL as RUN_BASE_MODEL, checkpoints

LOSS_WINDOW = 100


def figures(checkpoint: Path, base: Path, episodes: int, seed: int) -> dict:
    setup = load_setup(None, {"policy.checkpoint": str(checkpoint), "policy.base_model": str(base)})
    policy = load_models(setup, ["checkpoint"], seed, lambda line: None)["checkpoint"]
    return offline_summary(offline_check(setup, policy, episodes=episodes, seed=seed))


def row(label: str, cot_loss: float | None, summary: dict) -> str:
    follows = " | ".join(f"{summary['follows_guidance'][k]:.0%}" for k in OFFLINE_KINDS[1:])
    loss = "-" if cot_loss is None else f"{cot_loss:.3f}"
    return (f"| {label} | {loss} | {summary['pick_iou_median']:.2f} | {summary['pick_iou_ge_0_5']:.0%} | {follows} | "
            f"{summary['thought_seconds_median']:.2f} s |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--every", type=int, default=1, help="Every Nth checkpoint (the last always).")
    parser.add_argument("--baseline", type=Path, default=CHECKPOINT)
    parser.add_argument("--baseline-base-model", type=Path, default=BASE_MODEL)
    args = parser.parse_args()
    torch.set_num_threads(1)
    history = [json.loads(line) for line in (args.run / HISTORY_FILE).read_text().splitlines() if line.strip()]
    found = checkpoints(args.run)
    chosen = [c for i, c in enumerate(found) if i % args.every == args.every - 1 or c == found[-1]]
    print(f"offline figures on {args.episodes} layouts from seed {args.seed}")
    print("| checkpoint | CoT loss | pick IoU median | IoU >= 0.5 | " + " | ".join(OFFLINE_KINDS[1:]) + " | thought |")
    print("|---" * (5 + len(OFFLINE_KINDS) - 1) + "|")
    base = figures(args.baseline, args.baseline_base_model, args.episodes, args.seed)
    print(row(f"baseline {args.baseline.name}", None, base), flush=True)
    curve = []
    for checkpoint in chosen:
        step = int(checkpoint.name[5:])
        window = [h["cot_loss"] for h in history if step - LOSS_WINDOW < h["step"] <= step]
        loss = sum(window) / len(window) if window else None
        summary = figures(checkpoint, args.run / RUN_BASE_MODEL, args.episodes, args.seed)
        curve.append({"step": step, "cot_loss": loss, "offline": summary})
        print(row(checkpoint.name, loss, summary), flush=True)
    (args.run / "offline-curve.json").write_text(json.dumps(
        {"episodes": args.episodes, "seed": args.seed, "baseline": {"checkpoint": str(args.baseline), "offline": base},
         "curve": curve}, indent=2) + "\n")


if __name__ == "__main__":
    main()
