"""Host cost of the policy's calls at real depth: ATen ops and milliseconds per call, zero widths.

Qwen3-VL-2B's depths (28 decoder layers, 24 vision blocks) and the head's (24 blocks, 100
actions, 512-token sequence) at widths that cost next to nothing (`gpu_policy.ZERO_*`), fp32
on the CPU: what is left of a call is what the host spends launching it, the cost a GPU
cannot hide when the work per kernel is small. Per decoded token, per verification pass
(1 + 8 draft tokens), per prefill, per vision-tower call, per head chunk (10 steps) and per
image preprocessing, each eager as the app ran before and as it runs now: the vision
tower with its grid inputs computed once, the table preprocessing, the compiled passes
(dynamo's eager backend: the CPU's stand-in for the CUDA graphs, which replay a whole
captured call as one launch) and the head's loop on its graph's buffers (a CPU has no
graph to replay). Ops are counted at the dispatcher, one call each.

    .venv/bin/python bench/bench_host.py [--repeats 20]
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from gpu_policy import IMAGE_SIZE, TASK, real_depth_checkpoint, timed
from PIL import Image
from torch.utils._python_dispatch import TorchDispatchMode

from gta_app.policy.flow import GraphedLoop, sample_actions
from gta_app.policy.prompt import build_instruction, build_prompt
from gta_app.policy.reasoner import Reasoner
from gta_app.policy.vision import VisionEncoder
from gta_core.messages import Guidance

CPU = torch.device("cpu")
VIEW_SIZE = (256, 256)  # a view as a resize_short_side 256 checkpoint feeds it: 64 tokens, as the prompt below


class OpCounter(TorchDispatchMode):
    """Counts the ATen ops one call dispatches."""

    def __init__(self) -> None:
        super().__init__()
        self.ops = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops += 1
        return func(*args, **(kwargs or {}))


def measure(fn: Callable[[], object], repeats: int) -> tuple[float, int]:
    """(p50 ms, ATen ops of one call), after two warm calls."""
    fn()
    fn()
    counter = OpCounter()
    with counter:
        fn()
    return float(np.percentile(timed(fn, repeats, CPU), 50)), counter.ops


def row(what: str, variant: str, result: tuple[float, int], baseline: tuple[float, int] | None) -> None:
    ms, ops = result
    ratio = "baseline" if baseline is None else f"x{baseline[0] / ms:.2f} time, x{baseline[1] / max(ops, 1):.2f} ops"
    print(f"| {what:<22} | {variant:<46} | {ops:>6} | {ms:8.2f} | {ratio:<26} |")


def passes(reasoner: Reasoner, prompt_rgb: np.ndarray, prompt: str, length: int) -> Callable[[], None]:
    """One cached pass of `length` tokens after a prefilled prompt, rolled back after each call."""
    decoding, step = reasoner.prefill(reasoner.encode(prompt_rgb, prompt))
    tokens = step.logits[-1].argmax().view(1, 1).repeat(1, length)

    def call() -> None:
        reasoner.forward_tokens(tokens, decoding)
        reasoner.rollback(decoding, length)

    return call


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as work:
        loaded = real_depth_checkpoint(Path(work), CPU, torch.float32, zero_width=True)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (IMAGE_SIZE[1], IMAGE_SIZE[0], 3), dtype=np.uint8)
    resized = np.asarray(Image.fromarray(rgb).resize(VIEW_SIZE, Image.BILINEAR))
    pre = loaded.image_preprocessor
    eager = Reasoner(loaded.vlm, loaded.tokenizer, pre, cot_max_length=64)
    static = Reasoner(loaded.vlm, loaded.tokenizer, pre, cot_max_length=64, static_cache=True)
    compiled = Reasoner(loaded.vlm, loaded.tokenizer, pre, cot_max_length=64, max_span=8)
    compiled.compile_decode(mode=None, backend="eager")
    prompt = build_prompt(build_instruction(TASK, Guidance(), IMAGE_SIZE), 64)
    compiled.capture(rgb, prompt)
    print(f"torch {torch.__version__}, 1 thread, {args.repeats} repeats; p50 per call")
    print(f"| {'call':<22} | {'path':<46} | {'ops':>6} | {'ms':>8} | {'vs eager':<26} |")
    print(f"|{'-' * 24}|{'-' * 48}|{'-' * 8}|{'-' * 10}|{'-' * 28}|")

    base = measure(lambda: pre.processor(images=[resized], return_tensors="pt"), args.repeats)
    row("image preprocessing", "PIL image processor (before)", base, None)
    row("image preprocessing", "normalisation table + its patchify", measure(lambda: pre.patches(resized),
                                                                              args.repeats), base)
    patches = pre.patches(resized)
    visual = loaded.wrist_visual
    with torch.inference_mode():
        base = measure(lambda: visual(patches.pixel_values, grid_thw=patches.grid_thw), args.repeats)
    row("vision tower call", "grid inputs per call (before)", base, None)
    encoder = VisionEncoder(visual)
    row("vision tower call", "grid inputs computed once", measure(lambda: encoder(patches), args.repeats), base)
    encoded = eager.encode(rgb, prompt)
    row("prefill", f"{encoded.input_ids.shape[1]}-token prompt + vision, eager",
        measure(lambda: eager.prefill(encoded), args.repeats), None)
    for what, length in (("decoded token", 1), ("verification pass", 9)):
        base = measure(passes(eager, rgb, prompt, length), args.repeats)
        row(what, f"{length} token(s), DynamicCache, eager (before)", base, None)
        row(what, f"{length} token(s), static cache, eager", measure(passes(static, rgb, prompt, length),
                                                                    args.repeats), base)
        row(what, f"{length} token(s), static cache, compiled (dynamo eager)",
            measure(passes(compiled, rgb, prompt, length), args.repeats), base)
    head = loaded.head
    budget = head.vlm_token_budget(aux_tokens=64)
    features = torch.zeros(1, budget, head.config.feature_dim)
    wrist = torch.zeros(1, 64, head.config.feature_dim)
    proprio = torch.zeros(1, head.config.dim_proprio)
    loop = GraphedLoop()
    base = measure(lambda: sample_actions(head, features, wrist, proprio), args.repeats)
    row("head chunk (10 steps)", "eager (before)", base, None)
    row("head chunk (10 steps)", "padded context, the graph's buffers (no graph)",
        measure(lambda: sample_actions(head, features, wrist, proprio, pad=True, loop=loop), args.repeats), base)


if __name__ == "__main__":
    main()
