"""Hypothesis strategies of JSON values, for the property tests of what users write (specs,
config objects, JSONL lines)."""

from hypothesis import strategies as st


def json_values(max_int: int = 3, max_text: int = 4) -> st.SearchStrategy:
    """Nested JSON values: null, booleans, small ints up to ``max_int``, floats, short strings,
    and lists and objects of them."""
    scalars = (
        st.none() | st.booleans() | st.integers(-5, max_int) | st.floats(-3, 3)
        | st.text(max_size=max_text)
    )  # fmt: skip
    return st.recursive(
        scalars,
        lambda inner: st.lists(inner, max_size=3)
        | st.dictionaries(st.text(max_size=4), inner, max_size=2),
        max_leaves=6,
    )
