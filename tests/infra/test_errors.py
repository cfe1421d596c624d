"""The user-facing errors survive a process boundary: a rig's worker pool pickles a
failed solve's error back to the parent, which must report it, not break the pool."""

from __future__ import annotations

import pickle

import pytest

from anatomorph.tasks.errors import AnatomorphError, InputError, MeshError, SourceError, StepError
from anatomorph.tasks.limits import StepMemoryError, StepTimeout
from anatomorph.tasks.store import CorruptObject


@pytest.mark.parametrize("err", [
    InputError("/scans/a.ply", "has no faces"),
    MeshError("skin: 3 vertices"),
    AnatomorphError("x"), SourceError("wheel missing"), StepError("simulate: failed"),
    StepTimeout("remesh: over 10 s"), StepMemoryError("remesh: over 1 GB"), CorruptObject("obj ab12"),
])
def test_errors_pickle_with_their_message_and_fields(err):
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is type(err) and str(back) == str(err)
    if isinstance(err, InputError):
        assert (back.path, back.reason) == ("/scans/a.ply", "has no faces")
