"""The S3 store while its server is away: store calls wait with backoff and succeed once it is back, and
give up with a StoreError after ORCH_STORE_RETRY_S; the endpoint comes from ORCH_S3_ENDPOINT_URL."""

from __future__ import annotations

import logging
import threading
import time

import pytest
from services import S3Server

from db.objectfs import is_transient, storage_options
from db.store import SnapshotStore, StoreError

OUTAGE_S = 25.0
"""longer than the libraries' own retries of a refused connection (botocore's and s3fs's together took
up to ~12 s here), so that ours must wait"""


@pytest.fixture
def s3_store(s3: S3Server, monkeypatch: pytest.MonkeyPatch) -> SnapshotStore:
    monkeypatch.setenv("ORCH_S3_ENDPOINT_URL", s3.endpoint)
    return SnapshotStore(f"s3://{s3.new_bucket()}/prefix")


def _back_after(s3: S3Server, seconds: float) -> threading.Timer:
    s3.stop()
    timer = threading.Timer(seconds, s3.start)
    timer.daemon = True
    timer.start()
    return timer


def test_store_calls_wait_for_the_server_and_succeed(
    s3: S3Server, s3_store: SnapshotStore, caplog: pytest.LogCaptureFixture
) -> None:
    before = s3_store.put(b"written before the outage")
    caplog.set_level(logging.WARNING, logger="orch.store")
    back = _back_after(s3, OUTAGE_S)
    try:
        started = time.monotonic()
        during = s3_store.put(b"written during the outage")
        assert s3_store.get(before.uri) == b"written before the outage"
        waited = time.monotonic() - started
    finally:
        back.join()
    assert waited >= OUTAGE_S * 0.9, "the put went through while the server was away?"
    assert any("store unreachable" in r.getMessage() for r in caplog.records)
    assert SnapshotStore(s3_store.url).get(during.uri) == b"written during the outage"


def test_an_unreachable_store_gives_up_after_its_patience(
    s3: S3Server, s3_store: SnapshotStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    obj = s3_store.put(b"x")
    monkeypatch.setenv("ORCH_STORE_RETRY_S", "2")
    impatient = SnapshotStore(s3_store.url)
    # each call gives up after its patience plus the libraries' own retries of its last try (7-9 s a
    # call here, more on a loaded machine): the server stays away longer than both calls can take
    back = _back_after(s3, 120.0)
    try:
        with pytest.raises(StoreError, match="unreachable"):
            impatient.put(b"y")
        with pytest.raises(StoreError, match="unreachable"):
            impatient.get(obj.uri)
    finally:
        back.cancel()  # or it brings the server back again, in a later test
        back.join()
        s3.start()


def test_a_missing_object_is_not_retried(s3_store: SnapshotStore) -> None:
    obj = s3_store.put(b"z")
    uri = obj.uri.replace(obj.sha256, "0" * 64)
    started = time.monotonic()
    with pytest.raises(StoreError, match="missing"):
        s3_store.get(uri)
    assert time.monotonic() - started < 30


def test_settings_come_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ORCH_S3_ENDPOINT_URL", "http://minio:9000")
    assert storage_options("s3")["endpoint_url"] == "http://minio:9000"
    monkeypatch.delenv("ORCH_S3_ENDPOINT_URL")
    assert "endpoint_url" not in storage_options("s3")  # then botocore's own AWS_ENDPOINT_URL* apply
    assert storage_options("file") == {}
    assert is_transient(ConnectionRefusedError()) and not is_transient(FileNotFoundError())
    assert not is_transient(PermissionError()) and not is_transient(ValueError())
