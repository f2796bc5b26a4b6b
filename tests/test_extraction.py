"""How a block comes out (``jenga_viz.extraction``): one value, validated in one place."""

from __future__ import annotations

import pickle

import pytest

from jenga_viz.extraction import EXTRACT_MODES, PUSHED_MODES, Extraction, check_extract_mode


def test_each_extraction_says_what_it_does() -> None:
    e = Extraction
    assert [x.mode for x in e] == ["teleport", "push", "push", "tap", "feel"]
    assert {x for x in e if x.pushed} == {e.PUSH, e.CAREFUL_PUSH, e.TAP, e.FEEL}
    assert {x for x in e if x.can_stop} == {e.CAREFUL_PUSH}  # only a careful push ends with the block still in
    assert {x for x in e if x.can_be_careful} == {e.PUSH, e.CAREFUL_PUSH}
    assert PUSHED_MODES == ("push", "tap", "feel") and EXTRACT_MODES == ("teleport", "push", "tap", "feel")
    assert e.CAREFUL_PUSH.label == "push" and e.TELEPORT.label == "teleport"


def test_of_is_strict_and_chosen_reads_the_careful_box_as_the_page_does() -> None:
    assert Extraction.of("push") is Extraction.PUSH and Extraction.of("push", True) is Extraction.CAREFUL_PUSH
    assert Extraction.of("feel") is Extraction.FEEL
    assert Extraction.chosen("push", True) is Extraction.CAREFUL_PUSH
    assert Extraction.chosen("tap", True) is Extraction.TAP  # the box is greyed out for a tap
    with pytest.raises(ValueError, match="a tap is over before the tower answers"):
        Extraction.of("tap", careful=True)


@pytest.mark.parametrize("bad", ["flick", "", "PUSH", None, 3, ["push"], ("push",), b"push"])
def test_one_message_for_every_bad_name(bad) -> None:
    with pytest.raises(ValueError) as refused:
        Extraction.of(bad)
    assert str(refused.value) == f"unknown extract mode {bad!r}: choose 'teleport', 'push', 'tap', 'feel'"
    with pytest.raises(ValueError) as again:
        check_extract_mode(bad, False)  # the old name, kept for its importers, says the same
    assert str(again.value) == str(refused.value)


def test_an_extraction_crosses_a_process_pipe_as_itself() -> None:
    for e in Extraction:
        assert pickle.loads(pickle.dumps(e)) is e
