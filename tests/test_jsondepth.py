"""The nesting check run before every JSON decode, against a plain character-by-character
reference of the depth a decoder reaches."""
from __future__ import annotations

import json

import pytest
from hypothesis import given
from hypothesis import strategies as st

from servoflow.daemon.loop.jsondepth import MAX_DEPTH, TooDeep, check_depth


def reference_depth(text: str) -> int:
    """The deepest nesting a decoder reads: brackets outside strings, up to the point where a
    backslash outside a string makes the text invalid (a decoder stops there)."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch == "\\":
            break
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def too_deep(data: bytes, limit: int) -> bool:
    try:
        check_depth(data, limit)
    except TooDeep as exc:
        assert str(exc) == f"nested too deeply (more than {limit} levels of arrays and objects)"
        return True
    return False


TRICKY_TEXT = st.text(alphabet='[]{}"\\ab', max_size=12)
DOCS = st.recursive(
    st.none() | st.integers() | TRICKY_TEXT,
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(TRICKY_TEXT, inner, max_size=3),
    max_leaves=40,
)


@given(DOCS, st.integers(0, 6))
def test_valid_documents_are_refused_exactly_when_too_deep(doc: object, limit: int) -> None:
    text = json.dumps(doc)
    assert too_deep(text.encode(), limit) == (reference_depth(text) > limit)


@given(st.text(alphabet='[]{}"\\a:,', max_size=60), st.integers(0, 6))
def test_any_text_a_decoder_would_nest_too_deep_in_is_refused(text: str, limit: int) -> None:
    if reference_depth(text) > limit:
        assert too_deep(text.encode(), limit)


@pytest.mark.parametrize(("text", "deep"), [
    ("[" * MAX_DEPTH + "]" * MAX_DEPTH, False),
    ("[" * (MAX_DEPTH + 1) + "]" * (MAX_DEPTH + 1), True),
    ("[" * 50000, True),
    ('["' + "[" * 100 + '"]', False),                          # brackets in a string
    ('["\\"' + "[" * 100 + '"]', False),                       # after an escaped quote
    ('["\\\\"' + "[" * 100, True),                             # after an escaped backslash
    ('["' + "[" * 100, False),                                 # in an unterminated string
    ("[]" * 5000, False),                                      # many, but shallow
    ('{"targets": {"head": {"quat": [1, 0, 0, 0]}}}', False),
])
def test_examples(text: str, deep: bool) -> None:
    assert too_deep(text.encode(), MAX_DEPTH) == deep
