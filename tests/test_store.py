from __future__ import annotations

from pathlib import Path

import pytest
import torch

from db.store import CorruptObjectError, SnapshotStore, StoreError


def test_round_trip_keeps_tensors_and_metadata(store: SnapshotStore) -> None:
    tensors = {"policy.w": torch.randn(3, 4), "obs_rms.count": torch.tensor([5.0], dtype=torch.float64)}
    obj = store.put_tensors(tensors, {"iteration": "7"})
    back, meta = store.get_tensors(obj.uri)
    assert meta == {"iteration": "7"}
    assert set(back) == set(tensors)
    for k, v in tensors.items():
        assert torch.equal(back[k], v) and back[k].dtype == v.dtype


def test_objects_are_content_addressed_and_writes_idempotent(store: SnapshotStore) -> None:
    a = store.put(b"same bytes")
    b = store.put(b"same bytes")
    c = store.put(b"other bytes")
    assert a == b
    assert a.sha256 != c.sha256
    assert a.uri.endswith(a.sha256 + ".safetensors")
    assert a.bytes == len(b"same bytes")


def test_corruption_is_detected_on_read(store: SnapshotStore, tmp_path: Path) -> None:
    obj = store.put_tensors({"w": torch.ones(8)}, {})
    path = Path(obj.uri.removeprefix("file://"))
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptObjectError, match="corrupt"):
        store.get_tensors(obj.uri)


def test_missing_object_is_a_store_error(store: SnapshotStore) -> None:
    obj = store.put(b"x")
    Path(obj.uri.removeprefix("file://")).unlink()
    with pytest.raises(StoreError, match="missing"):
        store.get(obj.uri)


def test_uri_that_is_not_an_object_is_refused(store: SnapshotStore) -> None:
    with pytest.raises(StoreError, match="not a snapshot object"):
        store.get("file:///etc/passwd")


def test_memory_backend_works_through_fsspec() -> None:
    s = SnapshotStore("memory://orch-test-store")
    obj = s.put_tensors({"w": torch.zeros(2)}, {"k": "v"})
    assert obj.uri.startswith("memory://")
    assert s.get_tensors(obj.uri)[1] == {"k": "v"}


def test_loading_never_unpickles(store: SnapshotStore) -> None:
    import pickle

    obj = store.put(pickle.dumps({"evil": 1}))
    with pytest.raises(StoreError, match="not a safetensors file"):  # nothing is unpickled
        store.get_tensors(obj.uri)


def test_put_heals_an_object_whose_bytes_no_longer_match_its_name(store: SnapshotStore) -> None:
    obj = store.put_tensors({"w": torch.ones(8)}, {"k": "v"})
    path = Path(obj.uri.removeprefix("file://"))
    good = path.read_bytes()
    path.write_bytes(good[:-1] + bytes([good[-1] ^ 0xFF]))
    assert store.verify(obj.uri) is not None

    again = store.put_tensors({"w": torch.ones(8)}, {"k": "v"})

    assert again == obj
    assert path.read_bytes() == good
    assert store.verify(obj.uri) is None
    assert store.get_tensors(obj.uri)[1] == {"k": "v"}


def test_put_heals_a_truncated_object(store: SnapshotStore) -> None:
    obj = store.put(b"some snapshot bytes")
    Path(obj.uri.removeprefix("file://")).write_bytes(b"")
    store.put(b"some snapshot bytes")
    assert store.get(obj.uri) == b"some snapshot bytes"


def test_verify_says_why_an_object_does_not_verify(store: SnapshotStore) -> None:
    obj = store.put(b"bytes")
    assert store.verify(obj.uri) is None
    path = Path(obj.uri.removeprefix("file://"))
    path.write_bytes(b"other")
    assert "corrupt" in (store.verify(obj.uri) or "")
    path.unlink()
    assert "missing" in (store.verify(obj.uri) or "")
    assert "not a snapshot object" in (store.verify("file:///etc/passwd") or "")
