"""The structured chain of thought (CoT) the reasoner decodes: its tokens, parser and writer.

The grammar is the one GTA-VLA checkpoints were trained on: `<|cot_start|>`, then the
present parts joined by newlines in a fixed order (task, subtasks, current, objects, pick,
place, affordance, gripper path), then `\\n<|cot_end|>`. Coordinates are integers on the
model's 0..1000 scale. Model output is untrusted text, so `parse_cot` never raises: whatever
it cannot read becomes a line in `CoT.problems`, and everything it can read is kept.
"""

from __future__ import annotations

import re
from gta_core.messages import CoT, ModelBox, ModelPoint

COORD_SCALE = 1000

# Appended to the base Qwen3-VL tokenizer in exactly this order (token ids depend on it).
COT_TOKENS: tuple[str, ...] = (
    "<|cot_start|>",
    "<|cot_end|>",
    "<|objects_start|>",
    "<|objects_end|>",
    "<|pick_start|>",
    "<|pick_end|>",
    "<|place_start|>",
    "<|place_end|>",
    "<|affordance_2d_start|>",
    "<|affordance_2d_end|>",
    "<|gripper_path_2d_start|>",
    "<|gripper_path_2d_end|>",
)
COT_START, COT_END = COT_TOKENS[0], COT_TOKENS[1]
BOX_START, BOX_END = "<|box_start|>", "<|box_end|>"  # native Qwen tokens, not added


# --------------------------------------------------------------------------- writing


def format_point(point: ModelPoint) -> str:
    return f"({point[0]},{point[1]})"


def format_box(box: ModelBox) -> str:
    return f"({box[0]},{box[1]}),({box[2]},{box[3]})"


def box_tag(box: ModelBox) -> str:
    return f"{BOX_START}{format_box(box)}{BOX_END}"


def _format_objects(objects: tuple[tuple[str, ModelBox], ...]) -> str:
    # Consecutive boxes of one object share its name, as the training data writes them.
    entries: list[str] = []
    previous: str | None = None
    for name, box in objects:
        if entries and name == previous:
            entries[-1] += box_tag(box)
        else:
            entries.append(name + box_tag(box))
        previous = name
    return "<|objects_start|>" + ", ".join(entries) + "<|objects_end|>"


def format_cot(cot: CoT) -> str:
    """The exact compact text a checkpoint emits for `cot` ("" when it holds nothing)."""
    parts: list[str] = []
    if cot.task is not None:
        parts.append(f"<TASK>{cot.task}</TASK>")
    if cot.subtasks:
        parts.append(f"<SUBTASKS>{' -> '.join(cot.subtasks)}</SUBTASKS>")
    if cot.current is not None:
        parts.append(f"<CURRENT>{cot.current}</CURRENT>")
    if cot.objects:
        parts.append(_format_objects(cot.objects))
    if cot.pick is not None:
        parts.append(f"<|pick_start|>{cot.pick[0]}{box_tag(cot.pick[1])}<|pick_end|>")
    if cot.place is not None:
        parts.append(f"<|place_start|>{box_tag(cot.place)}<|place_end|>")
    if cot.affordance is not None:
        parts.append(f"<|affordance_2d_start|>{format_point(cot.affordance)}<|affordance_2d_end|>")
    if cot.gripper_path:
        path = ";".join(format_point(p) for p in cot.gripper_path)
        parts.append(f"<|gripper_path_2d_start|>{path}<|gripper_path_2d_end|>")
    if not parts:
        return ""
    return COT_START + "\n".join(parts) + "\n" + COT_END


# --------------------------------------------------------------------------- reading

# (field, opening tag, closing tag), in the order the grammar writes them.
_SECTIONS: tuple[tuple[str, str, str], ...] = (
    ("task", "<TASK>", "</TASK>"),
    ("subtasks", "<SUBTASKS>", "</SUBTASKS>"),
    ("current", "<CURRENT>", "</CURRENT>"),
    ("objects", "<|objects_start|>", "<|objects_end|>"),
    ("pick", "<|pick_start|>", "<|pick_end|>"),
    ("place", "<|place_start|>", "<|place_end|>"),
    ("affordance", "<|affordance_2d_start|>", "<|affordance_2d_end|>"),
    ("gripper_path", "<|gripper_path_2d_start|>", "<|gripper_path_2d_end|>"),
)
_OPENERS = {opener: (name, closer) for name, opener, closer in _SECTIONS}
_OPENER_RE = re.compile("|".join(re.escape(opener) for opener in _OPENERS))

# ASCII digits only, and few of them: int() of a huge digit run is slow or refused.
_NUMBER = r"\s*(-?[0-9]{1,9})\s*"
_POINT_RE = re.compile(rf"\({_NUMBER},{_NUMBER}\)")
_BOX_RE = re.compile(rf"\s*\({_NUMBER},{_NUMBER}\)\s*,\s*\({_NUMBER},{_NUMBER}\)\s*")
_BOX_TAG_RE = re.compile(re.escape(BOX_START) + "(.*?)" + re.escape(BOX_END), re.DOTALL)


def _snippet(text: str, limit: int = 40) -> str:
    text = text.strip()
    return repr(text if len(text) <= limit else text[:limit] + "...")


class _Reader:
    """Collects fields and problems while walking one CoT text."""

    def __init__(self) -> None:
        self.fields: dict[str, object] = {}
        self.problems: list[str] = []

    def _coords(self, values: tuple[str, ...], where: str) -> tuple[int, ...]:
        numbers = tuple(int(v) for v in values)
        if any(not 0 <= n <= COORD_SCALE for n in numbers):
            self.problems.append(f"{where}: coordinate outside 0..{COORD_SCALE} in {numbers}, clamped")
            numbers = tuple(min(max(n, 0), COORD_SCALE) for n in numbers)
        return numbers

    def point(self, text: str, where: str) -> ModelPoint | None:
        match = _POINT_RE.fullmatch(text.strip())
        if match is None:
            self.problems.append(f"{where}: expected (x,y), got {_snippet(text)}")
            return None
        x, y = self._coords(match.groups(), where)
        return (x, y)

    def box(self, text: str, where: str) -> ModelBox | None:
        match = _BOX_RE.fullmatch(text)
        if match is None:
            self.problems.append(f"{where}: expected (x1,y1),(x2,y2), got {_snippet(text)}")
            return None
        x1, y1, x2, y2 = self._coords(match.groups(), where)
        return (x1, y1, x2, y2)

    def named_boxes(self, body: str, where: str) -> list[tuple[str, ModelBox]]:
        """`name<box><box>, name2<box>`: text before a box names it; bare boxes keep the last name."""
        found: list[tuple[str, ModelBox]] = []
        name = ""
        position = 0
        for match in _BOX_TAG_RE.finditer(body):
            between = body[position : match.start()]
            if position == 0 or between.strip():
                name = (between if position == 0 else re.sub(r"^\s*,", "", between, count=1)).strip()
            box = self.box(match.group(1), where)
            if box is not None:
                found.append((name, box))
            position = match.end()
        rest = body[position:]
        if BOX_START in rest:
            self.problems.append(f"{where}: unterminated {BOX_START} in {_snippet(rest[rest.find(BOX_START):])}")
        elif position == 0:
            self.problems.append(f"{where}: expected name{BOX_START}(x1,y1),(x2,y2){BOX_END}, got {_snippet(body)}")
        elif rest.strip():
            self.problems.append(f"{where}: unexpected text {_snippet(rest)}")
        return found

    def section(self, name: str, opener: str, body: str) -> None:
        if name in self.fields:
            self.problems.append(f"{opener}: repeated, kept the first")
            return
        value: object = None
        if name in ("task", "current"):
            value = body.strip() or None
            if value is None:
                self.problems.append(f"{opener}: empty")
        elif name == "subtasks":
            steps = tuple(step.strip() for step in body.split("->"))
            value = tuple(step for step in steps if step) or None
            if value is None:
                self.problems.append(f"{opener}: empty")
            elif value != steps:
                self.problems.append(f"{opener}: empty step in {_snippet(body)}")
        elif name == "objects":
            value = tuple(self.named_boxes(body, opener)) or None
        elif name == "pick":
            boxes = self.named_boxes(body, opener)
            if len(boxes) > 1:
                self.problems.append(f"{opener}: {len(boxes)} boxes, kept the first")
            value = boxes[0] if boxes else None
        elif name == "place":
            boxes = self.named_boxes(body, opener)
            if len(boxes) > 1:
                self.problems.append(f"{opener}: {len(boxes)} boxes, kept the first")
            if boxes and boxes[0][0]:
                self.problems.append(f"{opener}: unexpected text {_snippet(boxes[0][0])}")
            value = boxes[0][1] if boxes else None
        elif name == "affordance":
            value = self.point(body, opener)
        elif name == "gripper_path":
            points = [self.point(item, opener) for item in body.split(";")]
            value = tuple(p for p in points if p is not None) or None
        if value is not None:
            self.fields[name] = value

    def body(self, text: str) -> None:
        position = 0
        while True:
            match = _OPENER_RE.search(text, position)
            stray = text[position : match.start() if match else len(text)]
            if stray.strip():
                self.problems.append(f"unexpected text {_snippet(stray)}")
            if match is None:
                return
            name, closer = _OPENERS[match.group()]
            end = text.find(closer, match.end())
            following = _OPENER_RE.search(text, match.end())
            if end == -1 or (following is not None and following.start() < end):
                # Missing closer: the section runs to the next opener and is dropped.
                self.problems.append(f"{match.group()}: no {closer}")
                position = following.start() if following else len(text)
                continue
            self.section(name, match.group(), text[match.end() : end])
            position = end + len(closer)


def parse_cot(text: str) -> CoT:
    """Read a CoT in the compact, spaced or multi-line form; never raises."""
    reader = _Reader()
    body = text
    start = body.find(COT_START)
    if start != -1:
        if body[:start].strip():
            reader.problems.append(f"text before {COT_START}: {_snippet(body[:start])}")
        body = body[start + len(COT_START) :]
    end = body.find(COT_END)
    if end != -1:
        if body[end + len(COT_END) :].strip():
            reader.problems.append(f"text after {COT_END}: {_snippet(body[end + len(COT_END):])}")
        body = body[:end]
    if COT_START in body:
        reader.problems.append(f"{COT_START} repeated")
        body = body.replace(COT_START, " ")
    if not body.strip():
        reader.problems.append("empty CoT")
    reader.body(body)
    return CoT(**reader.fields, problems=tuple(reader.problems))  # type: ignore[arg-type]


# --------------------------------------------------------------------------- overlays


def model_to_pixels(point: ModelPoint, image_size: tuple[int, int]) -> tuple[float, float]:
    """Pixel position in an image of `image_size` (width, height) for a 0..1000 point.

    The model scale truncates, so a value v stands for the pixel interval
    [v, v + 1) * size / 1000; its centre is returned (clamped to the image).
    """
    width, height = image_size
    x = min((point[0] + 0.5) * width / COORD_SCALE, width)
    y = min((point[1] + 0.5) * height / COORD_SCALE, height)
    return (x, y)


def model_box_to_pixels(box: ModelBox, image_size: tuple[int, int]) -> tuple[float, float, float, float]:
    x1, y1 = model_to_pixels((box[0], box[1]), image_size)
    x2, y2 = model_to_pixels((box[2], box[3]), image_size)
    return (x1, y1, x2, y2)
