"""The origin anchors remembered per model (``task.anchor_nodes_cached``): the same nodes
and report as computed afresh, one computation per key, callers' edits not kept, a
different key (another model or anchor table) computed anew. Tiny models made in code."""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.simulation.simulate import task as st
from tests.simulate.test_anchor_fibres import _forehead


def test_remembered_anchors_equal_fresh_ones_and_are_computed_once(monkeypatch):
    A, _, _, mus, _ = _forehead()
    table = {"sheet": 0.15}
    fresh = st.anchor_nodes(A, mus, table)
    assert len(fresh[0]) > 0
    calls = []
    real = st.anchor_nodes

    def counted(*a):
        calls.append(1)
        return real(*a)

    monkeypatch.setattr(st, "anchor_nodes", counted)
    monkeypatch.setattr(st, "_ANCHOR_MEMO", {})
    key = ("tets-digest", "muscles-digest", "sheet")
    n1, r1 = st.anchor_nodes_cached(key, A, mus, table)
    n1[:] = -1  # a caller's edit is not remembered
    r1["sheet_left"]["tets"] = -1
    n2, r2 = st.anchor_nodes_cached(key, A, mus, table)
    assert len(calls) == 1
    np.testing.assert_array_equal(n2, fresh[0])
    assert r2 == fresh[1]
    # another key (here: another anchor table) is computed, not taken from the memo
    n3, _ = st.anchor_nodes_cached(("tets-digest", "muscles-digest", "sheet-0.3"), A, mus, {"sheet": 0.3})
    assert len(calls) == 2 and len(n3) > len(n2)
    # no key: always computed
    st.anchor_nodes_cached(None, A, mus, table)
    assert len(calls) == 3
