"""Lossless draft decoding of the CoT, the draft being the previous cycle's CoT.

Between two reasoning cycles the scene barely changes, so the new chain of thought is
usually the previous one with a few coordinates moved; after a guidance or task change it
still shares most lines. With the previous CoT as the draft, each pass feeds the last
accepted token plus the next `span` draft tokens through the KV cache at once
(`Reasoner.forward_tokens`), keeps the draft tokens that agree with the model's own greedy
choice, takes the model's token at the first disagreement and crops the cache past it
(`Reasoner.rollback`). Acceptance is greedy only, so the tokens are those of plain greedy
decoding, and the features kept are the verified pass's hidden states of exactly the
tokens plain decoding feeds (the last token, `<|cot_end|>` or the one at `cot_max_length`,
is never fed, nor ever drafted). A pass over several tokens rounds differently from
single-token steps (fp32 features agree to ~1e-5), so a token could differ only where two
logits tie to within that rounding.

Alignment. A draft token the model rejects is taken for a substitution (a digit of a
coordinate changed), so the draft goes on right after it; so are up to `GUESSES` rejections
in a row (the digits of one coordinate). Past that the draft re-aligns prompt-lookup style on
a suffix of the output (up to `MAX_NGRAM` tokens) found in the previous CoT: the longest
within `WINDOW` tokens of where the output should stand in it (edits are local), else the
longest of at least two tokens anywhere (a line added or dropped), the nearest on ties.
Without a match a pass carries no draft (a plain single-token step, the compiled one if
there is one) until a match appears.

Span. The first pass verifies up to the cap; the span doubles (up to the cap) after a pass
that accepted draft tokens and halves after one that accepted none, so an aligned draft is
verified in long spans and one that has lost its way costs little. On a GPU a decode step is
bound by reading the weights, so verifying tens of tokens costs about one step and a
rejected span is nearly free: the cap is 32. On a CPU at real sizes a pass costs more with
every token fed once past a few, so a long rejected span costs real decode steps: the cap is 8.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from gta_app.policy.reasoner import Decoding, Reasoner, Step

GUESSES = 3  # rejections in a row still taken for substitutions
MAX_NGRAM = 8  # longest output suffix looked up in the previous CoT when re-aligning
WINDOW = 4  # matches this close to where the output should be come first; one-token ones only count here
GPU_MAX_SPAN = 32
CPU_MAX_SPAN = 8


def default_max_span(device: torch.device) -> int:
    """The span cap for `device`: long where a verification pass is memory-bound (GPU)."""
    return GPU_MAX_SPAN if device.type == "cuda" else CPU_MAX_SPAN


class DraftAligner:
    """Where the output stands in the previous CoT, and what that proposes next.

    Indices into the previous CoT line up with the output's: both start at <|cot_start|>.
    """

    def __init__(self, previous: Sequence[int], *, stop_id: int | None = None) -> None:
        self.previous = list(previous)
        self.stop_id = stop_id
        self.cursor: int | None = 1  # index of the next proposed token; None when lost
        self._shift = 0  # previous index minus output index, at the last alignment
        self._guesses = 0  # substitutions guessed since the draft last agreed with the model
        self._positions: dict[int, list[int]] = {}
        for index, token in enumerate(self.previous):
            self._positions.setdefault(token, []).append(index)

    def propose(self, span: int) -> list[int]:
        """Up to `span` draft tokens, never the stop token (plain decoding stops before feeding it)."""
        if self.cursor is None or span <= 0:
            return []
        proposal = self.previous[self.cursor : self.cursor + span]
        if self.stop_id in proposal:
            proposal = proposal[: proposal.index(self.stop_id)]
        return proposal

    def accept(self, count: int) -> None:
        """The first `count` proposed tokens were accepted."""
        if count:
            assert self.cursor is not None
            self.cursor += count
            self._guesses = 0

    def observe(self, output: Sequence[int]) -> None:
        """The model chose `output[-1]`: follow the draft if it agrees, re-align if not."""
        token = output[-1]
        cursor = self.cursor
        if cursor is not None and cursor < len(self.previous) and self.previous[cursor] == token:
            self.cursor, self._guesses = cursor + 1, 0
            return
        expected = len(output) + self._shift  # where the next token would be after a substitution
        if cursor is not None and self._guesses < GUESSES and expected < len(self.previous):
            self.cursor, self._guesses = expected, self._guesses + 1
            return
        self._guesses = 0
        self.cursor = self._lookup(output, expected)
        if self.cursor is not None:
            self._shift = self.cursor - len(output)

    def _lookup(self, output: Sequence[int], expected: int) -> int | None:
        """The index after a suffix of `output` found in the previous CoT: near `expected` first, then longest."""
        best: tuple[tuple[bool, int, int], int] | None = None
        for end in self._positions.get(output[-1], ()):
            start = end + 1
            if start >= len(self.previous):
                continue
            length = 1
            while (length < MAX_NGRAM and length < len(output) and end >= length
                   and self.previous[end - length] == output[-1 - length]):
                length += 1
            distance = abs(start - expected)
            if length == 1 and distance > WINDOW:
                continue
            score = (distance <= WINDOW, length, -distance)
            if best is None or score > best[0]:
                best = (score, start)
        return None if best is None else best[1]


def check_draft(draft: Sequence[int], vocab_rows: int) -> list[int]:
    """The draft as a list of ints; ids the embedding does not have are refused by value."""
    tokens = [int(t) for t in draft]
    bad = [t for t in tokens if not 0 <= t < vocab_rows]
    if bad:
        raise ValueError(f"draft token ids must be in [0, {vocab_rows}), got {bad[:5]}")
    return tokens


def decode_with_draft(
    reasoner: Reasoner, decoding: Decoding, step: Step, limit: int, *,
    stop: bool, draft: Sequence[int], max_span: int,
) -> bool:
    """Greedy decoding verified against `draft`; the same contract as `Reasoner._decode`.

    Generated ids go to `decoding.token_ids` and one features block per pass (the fed token
    and the accepted drafts) to `decoding.features`; returns True if <|cot_end|> ended it.
    """
    output = decoding.token_ids
    aligner = DraftAligner(draft, stop_id=reasoner.cot_end_id if stop else None)
    span = max_span
    pending = int(step.logits[-1].argmax())
    while True:
        output.append(pending)
        if stop and pending == reasoner.cot_end_id:
            return True
        if len(output) >= limit:
            return False
        aligner.observe(output)
        # Plain decoding feeds every id but the one at `limit`: drafts stop short of it.
        proposal = aligner.propose(min(span, limit - 1 - len(output)))
        step = reasoner.forward_tokens(torch.tensor([[pending, *proposal]], device=reasoner.device), decoding)
        choices = step.logits.argmax(-1).tolist()
        accepted = 0
        while accepted < len(proposal) and proposal[accepted] == choices[accepted]:
            accepted += 1
        reasoner.rollback(decoding, len(proposal) - accepted)
        decoding.features.append(step.features[: accepted + 1])
        output.extend(proposal[:accepted])
        aligner.accept(accepted)
        decoding.draft_tokens += len(proposal)
        decoding.accepted_tokens += accepted
        if proposal:
            span = min(max_span, span * 2) if accepted else max(1, span // 2)
        pending = choices[accepted]


class DraftStore:
    """The latest CoT: the next cycle's draft, whatever prompt or epoch it was thought for.

    Verification keeps exactly the tokens of greedy decoding, so a draft can cost passes but
    never change a thought. After a guidance or task change most of the last CoT still holds
    (the scene, the plan's steps), which makes the new epoch's first thought, the one the
    operator and the transition watchdog wait for, a fraction of one pass per token.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._tokens: tuple[int, ...] | None = None

    def latest(self) -> tuple[int, ...] | None:
        with self._lock:
            return self._tokens

    def remember(self, token_ids: Sequence[int]) -> None:
        with self._lock:
            self._tokens = tuple(token_ids)
