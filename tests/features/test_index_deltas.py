"""Index arrays as modular first differences: every value that fits the dtype comes back, whatever the size of
its differences; a value that does not fit is refused, not wrapped."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from lyftprep.features.index_deltas import from_deltas, narrowed, to_deltas


@settings(max_examples=80, deadline=None)
@given(
    values=hnp.arrays(
        np.int64,
        hnp.array_shapes(min_dims=1, max_dims=2, min_side=0, max_side=12),
        elements=st.integers(-32768, 32767),
    ),
    axis=st.integers(0, 1),
    dtype=st.sampled_from([np.int16, np.int32]),
)
def test_values_that_fit_come_back(values, axis, dtype):
    axis = min(axis, values.ndim - 1)
    d = to_deltas(values, axis, dtype)
    assert d.dtype == dtype and d.shape == values.shape
    back = from_deltas(d, axis)
    assert back.dtype == np.int32 and np.array_equal(back, values)


def test_ascending_pool_indices_give_small_differences():
    history = np.array([[0, 79, 156, -1], [1, 80, 157, 231]], dtype=np.int32)
    d = to_deltas(history, 1, np.int16)
    assert d.tolist() == [[0, 79, 77, -157], [1, 79, 77, 74]]
    assert np.array_equal(from_deltas(d, 1), history)


def test_values_past_the_dtype_are_refused():
    with pytest.raises(ValueError, match="do not fit"):
        to_deltas(np.array([0, 40_000]), 0, np.int16)
    with pytest.raises(ValueError, match="do not fit"):
        narrowed(np.array([-40_000]), np.int16)
    assert narrowed(np.array([-2, 5]), np.int16).dtype == np.int16
