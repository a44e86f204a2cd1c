"""CoT grammar: official token order, exact compact form, tolerant total parser."""

from __future__ import annotations

import string

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gta_app.policy.cot import COT_TOKENS, format_cot, model_box_to_pixels, model_to_pixels, parse_cot
from gta_core.messages import CoT

FULL = (
    "<|cot_start|><TASK>put the red cup in the bowl</TASK>\n"
    "<SUBTASKS>pick up the red cup -> place it in the bowl</SUBTASKS>\n"
    "<CURRENT>pick up the red cup</CURRENT>\n"
    "<|objects_start|>red cup<|box_start|>(312,312),(468,520)<|box_end|><|box_start|>(600,100),(700,200)<|box_end|>, "
    "bowl<|box_start|>(10,20),(300,400)<|box_end|><|objects_end|>\n"
    "<|pick_start|>red cup<|box_start|>(312,312),(468,520)<|box_end|><|pick_end|>\n"
    "<|place_start|><|box_start|>(10,20),(300,400)<|box_end|><|place_end|>\n"
    "<|affordance_2d_start|>(390,416)<|affordance_2d_end|>\n"
    "<|gripper_path_2d_start|>(390,416);(300,350);(200,300);(150,250);(155,210)<|gripper_path_2d_end|>\n"
    "<|cot_end|>"
)
FULL_COT = CoT(
    task="put the red cup in the bowl",
    subtasks=("pick up the red cup", "place it in the bowl"),
    current="pick up the red cup",
    objects=(("red cup", (312, 312, 468, 520)), ("red cup", (600, 100, 700, 200)), ("bowl", (10, 20, 300, 400))),
    pick=("red cup", (312, 312, 468, 520)),
    place=(10, 20, 300, 400),
    affordance=(390, 416),
    gripper_path=((390, 416), (300, 350), (200, 300), (150, 250), (155, 210)),
)

SPACED = """
<|cot_start|>
<TASK> put the red cup in the bowl </TASK>
<SUBTASKS> pick up the red cup  ->  place it in the bowl </SUBTASKS>
<CURRENT>
  pick up the red cup
</CURRENT>
<|objects_start|> red cup <|box_start|>( 312, 312 ), ( 468, 520 )<|box_end|> <|box_start|>(600,100), (700,200)<|box_end|>,
 bowl <|box_start|> (10,20),(300,400) <|box_end|> <|objects_end|>
<|pick_start|> red cup <|box_start|>(312, 312),(468, 520)<|box_end|> <|pick_end|>
<|place_start|> <|box_start|>(10,20),(300,400)<|box_end|> <|place_end|>
<|affordance_2d_start|> (390, 416) <|affordance_2d_end|>
<|gripper_path_2d_start|> (390,416); (300,350) ;(200,300);(150,250);(155,210) <|gripper_path_2d_end|>
<|cot_end|>
"""


def test_added_tokens_in_official_order() -> None:
    assert COT_TOKENS == (
        "<|cot_start|>", "<|cot_end|>", "<|objects_start|>", "<|objects_end|>",
        "<|pick_start|>", "<|pick_end|>", "<|place_start|>", "<|place_end|>",
        "<|affordance_2d_start|>", "<|affordance_2d_end|>",
        "<|gripper_path_2d_start|>", "<|gripper_path_2d_end|>",
    )  # fmt: skip


def test_full_cot_parses_and_formats_exactly() -> None:
    assert parse_cot(FULL) == FULL_COT
    assert format_cot(FULL_COT) == FULL


def test_spaced_and_multiline_form_reads_like_compact() -> None:
    assert parse_cot(SPACED) == FULL_COT


def test_boundary_tokens_are_optional() -> None:
    inner = FULL.removeprefix("<|cot_start|>").removesuffix("<|cot_end|>")
    assert parse_cot(inner) == FULL_COT
    assert parse_cot("<|cot_start|>" + inner) == FULL_COT
    assert parse_cot(inner + "<|cot_end|>") == FULL_COT


def test_absent_parts_are_skipped_in_order() -> None:
    cot = CoT(task="wipe the table", affordance=(0, 1000))
    text = format_cot(cot)
    assert text == "<|cot_start|><TASK>wipe the table</TASK>\n<|affordance_2d_start|>(0,1000)<|affordance_2d_end|>\n<|cot_end|>"
    assert parse_cot(text) == cot
    assert format_cot(CoT()) == ""


def test_out_of_order_sections_are_read() -> None:
    text = "<|pick_start|>cup<|box_start|>(1,2),(3,4)<|box_end|><|pick_end|><TASK>t</TASK>"
    assert parse_cot(text) == CoT(task="t", pick=("cup", (1, 2, 3, 4)))


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("", "empty CoT"),
        ("<TASK>a</TASK> hello", "unexpected text 'hello'"),
        ("<TASK>a</TASK><|cot_end|>more", "text after <|cot_end|>: 'more'"),
        ("<TASK>a</TASK><TASK>b</TASK>", "<TASK>: repeated, kept the first"),
        ("<TASK>a<CURRENT>b</CURRENT>", "<TASK>: no </TASK>"),
        ("<TASK>  </TASK>", "<TASK>: empty"),
        ("<SUBTASKS>a -> -> b</SUBTASKS>", "<SUBTASKS>: empty step in 'a -> -> b'"),
        ("<|affordance_2d_start|>(1;2)<|affordance_2d_end|>", "<|affordance_2d_start|>: expected (x,y), got '(1;2)'"),
        (
            "<|affordance_2d_start|>(1200,-5)<|affordance_2d_end|>",
            "<|affordance_2d_start|>: coordinate outside 0..1000 in (1200, -5), clamped",
        ),
        ("<|pick_start|>cup<|pick_end|>", "<|pick_start|>: expected name<|box_start|>(x1,y1),(x2,y2)<|box_end|>, got 'cup'"),
        ("<|objects_start|>cup<|box_start|>(1,2),(3<|objects_end|>", "<|objects_start|>: unterminated <|box_start|> in '<|box_start|>(1,2),(3'"),
        ("<|place_start|>bowl<|box_start|>(1,2),(3,4)<|box_end|><|place_end|>", "<|place_start|>: unexpected text 'bowl'"),
    ],
)
def test_problems_are_reported_specifically(text: str, problem: str) -> None:
    assert problem in parse_cot(text).problems


def test_out_of_range_coordinates_are_clamped() -> None:
    assert parse_cot("<|affordance_2d_start|>(1200,-5)<|affordance_2d_end|>").affordance == (1000, 0)


def test_broken_section_does_not_lose_the_rest() -> None:
    text = FULL.replace("<|affordance_2d_end|>", "")
    cot = parse_cot(text)
    assert cot.affordance is None
    assert cot.gripper_path == FULL_COT.gripper_path and cot.pick == FULL_COT.pick
    assert cot.problems == ("<|affordance_2d_start|>: no <|affordance_2d_end|>",)


def test_output_cut_at_max_length_keeps_finished_parts() -> None:
    cut = FULL[: FULL.index("(200,300)")]
    cot = parse_cot(cut)
    assert cot.affordance == (390, 416) and cot.gripper_path == ()
    assert cot.problems == ("<|gripper_path_2d_start|>: no <|gripper_path_2d_end|>",)


def test_bad_path_point_is_dropped_and_named() -> None:
    cot = parse_cot("<|gripper_path_2d_start|>(1,2);(x,4);(5,6)<|gripper_path_2d_end|>")
    assert cot.gripper_path == ((1, 2), (5, 6))
    assert cot.problems == ("<|gripper_path_2d_start|>: expected (x,y), got '(x,4)'",)


def test_model_points_map_back_into_their_pixel_interval() -> None:
    for width in (256, 480, 640):
        for value in range(0, 1001):
            x, _ = model_to_pixels((value, 0), (width, width))
            assert 0 <= x <= width
            assert min(int(x * 1000 / width), 1000) == value
    assert model_box_to_pixels((0, 0, 1000, 1000), (640, 480)) == (0.32, 0.24, 640, 480)


# --------------------------------------------------------------------------- properties

_WORDS = string.ascii_letters + string.digits + " .,'_-"
phrase = st.text(alphabet=_WORDS, min_size=1, max_size=20).map(str.strip).filter(bool)
step = phrase.filter(lambda s: "->" not in s and not s.startswith(">") and not s.endswith("-"))
coord = st.integers(0, 1000)
box = st.tuples(coord, coord, coord, coord)
name = st.text(alphabet=_WORDS, max_size=12).map(str.strip)


@st.composite
def valid_cots(draw: st.DrawFn) -> CoT:
    cot = CoT(
        task=draw(st.none() | phrase),
        subtasks=tuple(draw(st.lists(step, max_size=4))),
        current=draw(st.none() | phrase),
        objects=tuple(draw(st.lists(st.tuples(name, box), max_size=4))),
        pick=draw(st.none() | st.tuples(name, box)),
        place=draw(st.none() | box),
        affordance=draw(st.none() | st.tuples(coord, coord)),
        gripper_path=tuple(draw(st.lists(st.tuples(coord, coord), max_size=6))),
    )
    if cot == CoT():
        cot = CoT(task="t")
    return cot


@settings(max_examples=150, deadline=None)
@given(valid_cots())
def test_format_then_parse_is_identity(cot: CoT) -> None:
    text = format_cot(cot)
    assert parse_cot(text) == cot
    assert parse_cot(text.replace("\n", "\n  ").replace("<|box_start|>", " <|box_start|> ")) == cot


def _assert_well_formed(cot: CoT) -> None:
    assert isinstance(cot, CoT) and all(isinstance(p, str) for p in cot.problems)
    boxes = [b for _, b in cot.objects] + ([cot.pick[1]] if cot.pick else []) + ([cot.place] if cot.place else [])
    values = [v for b in boxes for v in b] + [v for p in (*cot.gripper_path, *([cot.affordance] if cot.affordance else ())) for v in p]
    assert all(0 <= v <= 1000 for v in values)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.text())
def test_parser_is_total_on_arbitrary_text(text: str) -> None:
    _assert_well_formed(parse_cot(text))


_FRAGMENTS = (*COT_TOKENS, "<|box_start|>", "<|box_end|>", "<TASK>", "</TASK>", "<SUBTASKS>", "</SUBTASKS>",
              "<CURRENT>", "</CURRENT>", "(", ")", ",", ";", "->", "\n", " ", "12", "-3", "1000", "99999999999", "cup", "٣")  # fmt: skip


@settings(max_examples=200, deadline=None)
@given(st.lists(st.sampled_from(_FRAGMENTS), max_size=40).map("".join))
def test_parser_is_total_on_grammar_soup(text: str) -> None:
    _assert_well_formed(parse_cot(text))


@settings(max_examples=200, deadline=None)
@given(valid_cots(), st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 3), st.sampled_from(_FRAGMENTS)), min_size=1, max_size=5))
def test_parser_is_total_on_mutated_cots(cot: CoT, edits: list[tuple[int, int, str]]) -> None:
    text = format_cot(cot)
    for at, cut, insert in edits:
        at %= len(text) + 1
        text = text[:at] + insert + text[at + cut :]
    _assert_well_formed(parse_cot(text))
