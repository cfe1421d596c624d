import numpy as np
import pytest

from anatomorph.tasks.store import (CorruptObject, MissingObject, Ref, Store, decode_npz, decode_ply,
                          encode_npz, encode_ply)


@pytest.fixture
def store(tmp_path):
    return Store(tmp_path / "cache")


def test_npz_bytes_are_deterministic_and_round_trip():
    a = {"b": np.arange(6, dtype=np.int64).reshape(2, 3), "a": np.linspace(0, 1, 5)}
    d1, d2 = encode_npz(a), encode_npz(dict(reversed(list(a.items()))))
    assert d1 == d2
    back = decode_npz(d1)
    assert back.keys() == a.keys()
    for k in a:
        assert back[k].dtype == a[k].dtype and np.array_equal(back[k], a[k])


def test_ply_round_trip_keeps_order_and_fields():
    rng = np.random.default_rng(0)
    V = rng.normal(size=(7, 3))
    F = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6]])
    data = encode_ply(V, F, {"q": np.arange(7.0), "id": np.arange(7)})
    V2, F2, extra = decode_ply(data)
    assert np.array_equal(V, V2) and np.array_equal(F, F2)
    assert np.array_equal(extra["q"], np.arange(7.0)) and np.array_equal(extra["id"], np.arange(7))


def test_ply_opens_in_trimesh():
    import io

    import trimesh

    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    m = trimesh.load(io.BytesIO(encode_ply(V, F)), file_type="ply", process=False)
    assert np.allclose(m.vertices, V) and np.array_equal(m.faces, F)


def test_same_content_same_ref(store):
    r1 = store.put_json({"a": 1, "b": [1, 2]})
    r2 = store.put_json({"b": [1, 2], "a": 1})
    assert r1 == r2 and store.load_json(r1) == {"a": 1, "b": [1, 2]}
    assert store.path(r1).name == r1.digest + ".json"


def test_json_nan_becomes_null(store):
    assert store.load_json(store.put_json({"x": float("nan")})) == {"x": None}


def test_flipped_byte_is_detected_and_removed(store):
    ref = store.put_arrays(x=np.arange(1000.0))
    p = store.path(ref)
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    p.write_bytes(bytes(raw))
    assert not store.verify(ref)
    assert not p.exists()
    with pytest.raises(MissingObject):
        store.load_arrays(ref)


def test_corrupt_read_raises(store):
    ref = store.put_arrays(x=np.arange(10.0))
    store.path(ref).write_bytes(b"garbage")
    with pytest.raises(CorruptObject):
        store.load_arrays(ref)


def test_missing_object(store):
    with pytest.raises(MissingObject):
        store.get_bytes(Ref("json", "0" * 64, ".json"))


def test_failed_write_leaves_nothing(store, monkeypatch):
    import os

    def boom(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(OSError):
        store.put_arrays(x=np.arange(10.0))
    monkeypatch.undo()
    leftovers = [p for p in store.objects.rglob("*") if p.is_file()]
    assert leftovers == []


def test_record_round_trip_and_garbage_record(store):
    ref = store.put_json([1])
    store.write_record("ab" * 32, {"outputs": {"x": ref}, "step": "s"})
    assert store.read_record("ab" * 32)["outputs"]["x"] == ref
    store.record_path("cd" * 32).parent.mkdir(parents=True, exist_ok=True)
    store.record_path("cd" * 32).write_text("{not json")
    assert store.read_record("cd" * 32) is None
