from __future__ import annotations

import pytest
import torch
from services import S3Server

from db.objectfs import open_filesystem
from db.store import CorruptObjectError, SnapshotStore, StoreError


@pytest.fixture(params=["file", "s3"])
def store(request: pytest.FixtureRequest, tmp_path, monkeypatch: pytest.MonkeyPatch) -> SnapshotStore:
    """This suite runs on a local folder and on an S3 server (moto's, through ORCH_S3_ENDPOINT_URL)."""
    if request.param == "file":
        return SnapshotStore(f"file://{tmp_path / 'store'}")
    s3: S3Server = request.getfixturevalue("s3")
    monkeypatch.setenv("ORCH_S3_ENDPOINT_URL", s3.endpoint)
    return SnapshotStore(f"s3://{s3.new_bucket()}/orch/store")


def corrupt_object(uri: str) -> None:
    """Flip the last byte of the object at `uri`, on whichever filesystem holds it."""
    fs, path = open_filesystem(uri)
    data = bytearray(fs.cat_file(path))
    data[-1] ^= 0xFF
    fs.pipe_file(path, bytes(data))


def remove_object(uri: str) -> None:
    fs, path = open_filesystem(uri)
    fs.rm(path)


def read_object(uri: str) -> bytes:
    fs, path = open_filesystem(uri)
    return bytes(fs.cat_file(path))


def write_object(uri: str, data: bytes) -> None:
    """Replace the object's bytes behind the store's back."""
    fs, path = open_filesystem(uri)
    fs.pipe_file(path, data)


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


def test_corruption_is_detected_on_read(store: SnapshotStore) -> None:
    obj = store.put_tensors({"w": torch.ones(8)}, {})
    corrupt_object(obj.uri)
    with pytest.raises(CorruptObjectError, match="corrupt"):
        store.get_tensors(obj.uri)


def test_missing_object_is_a_store_error(store: SnapshotStore) -> None:
    obj = store.put(b"x")
    remove_object(obj.uri)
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
    good = read_object(obj.uri)
    write_object(obj.uri, good[:-1] + bytes([good[-1] ^ 0xFF]))
    assert store.verify(obj.uri) is not None

    again = store.put_tensors({"w": torch.ones(8)}, {"k": "v"})

    assert again == obj
    assert read_object(obj.uri) == good
    assert store.verify(obj.uri) is None
    assert store.get_tensors(obj.uri)[1] == {"k": "v"}


def test_put_heals_a_truncated_object(store: SnapshotStore) -> None:
    obj = store.put(b"some snapshot bytes")
    write_object(obj.uri, b"")
    store.put(b"some snapshot bytes")
    assert store.get(obj.uri) == b"some snapshot bytes"


def test_verify_says_why_an_object_does_not_verify(store: SnapshotStore) -> None:
    obj = store.put(b"bytes")
    assert store.verify(obj.uri) is None
    write_object(obj.uri, b"other")
    assert "corrupt" in (store.verify(obj.uri) or "")
    remove_object(obj.uri)
    assert "missing" in (store.verify(obj.uri) or "")
    assert "not a snapshot object" in (store.verify("file:///etc/passwd") or "")
