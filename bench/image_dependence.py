"""How much a checkpoint's chain of thought depends on the image: teacher-forced CoT
cross-entropy on layout-pretraining samples with each sample's own primary view, against the
same samples with the next sample's view. A reasoner that reads the image does worse with the
wrong one; equal figures mean the CoT ignores the image.

    .venv/bin/python bench/image_dependence.py CHECKPOINT BASE_MODEL [--samples 30] [--first 30000]
"""

from __future__ import annotations

import argparse
import statistics
from dataclasses import replace
from pathlib import Path

import torch
import torch.nn.functional as F

from gta_app.cli import load_setup
from gta_app.policy.checkpoint import load_checkpoint
from gta_app.training.layouts import LayoutData
from gta_app.training.loop import NUM_ACTIONS
from gta_app.training.objective import IGNORE, Objective, encode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("base_model", type=Path)
    parser.add_argument("--samples", type=int, default=30)
    parser.add_argument("--first", type=int, default=30000, help="First layout sample (of 40,000).")
    args = parser.parse_args()
    torch.set_num_threads(1)
    loaded = load_checkpoint(args.checkpoint, args.base_model)
    objective = Objective(loaded)
    data = LayoutData(load_setup(None, {}), 40000, NUM_ACTIONS)
    own, other = [], []
    with torch.no_grad():
        for i in range(args.first, args.first + args.samples):
            sample = encode(loaded, data.sample(i), data.instruction(i))
            wrong_view = encode(loaded, data.sample(i + 1), data.instruction(i + 1)).primary
            for primary, losses in ((sample.primary, own), (wrong_view, other)):
                logits = objective.teacher_forced(replace(sample, primary=primary)).logits
                losses.append(F.cross_entropy(logits[:-1], sample.labels[0, 1:], ignore_index=IGNORE).item())
    print(f"{args.checkpoint}: CoT cross-entropy over {args.samples} samples, own view {statistics.mean(own):.6f}, "
          f"another sample's view {statistics.mean(other):.6f} (x{statistics.mean(other) / statistics.mean(own):.4f})")


if __name__ == "__main__":
    main()
