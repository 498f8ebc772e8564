"""Content-addressed snapshot store behind an fsspec URL.

Objects live at ``<root>/objects/<sha[:2]>/<sha>.safetensors``; the object's name is the sha256 of its
bytes, so a retried write is harmless and a read verifies what it got.
"""

from __future__ import annotations

import hashlib
import json
import posixpath
import struct
import uuid
from dataclasses import dataclass
from typing import TYPE_CHECKING

from db.objectfs import StoreError, StoreUnreachable, open_filesystem
from db.roles import Role as Role  # the workers import it from here, the one part of db they may import

if TYPE_CHECKING:  # torch and safetensors load when tensors are read or written, not to name an object
    import torch

SUFFIX = ".safetensors"


class CorruptObjectError(StoreError):
    """An object's bytes do not match the sha256 it is named by."""


@dataclass(frozen=True)
class StoredObject:
    uri: str
    sha256: str
    bytes: int


def sha256_of_uri(uri: str) -> str:
    name = posixpath.basename(uri)
    if not name.endswith(SUFFIX) or len(name) != 64 + len(SUFFIX):
        raise StoreError(f"not a snapshot object URI: {uri}")
    return name[: -len(SUFFIX)]


class SnapshotStore:
    """Write-once object store; ``url`` is any fsspec URL (``file://./orch-store``, ``s3://bucket/x``).

    Remote stores (S3 and others) take their settings from the environment and retry while
    unreachable (db/objectfs.py).
    """

    def __init__(self, url: str) -> None:
        self.url = url.rstrip("/")
        self._fs, root = open_filesystem(self.url)
        self._root = root.rstrip("/") or "/"
        self._protocol = self._fs.protocol if isinstance(self._fs.protocol, str) else self._fs.protocol[0]

    def _path(self, sha: str) -> str:
        return posixpath.join(self._root, "objects", sha[:2], sha + SUFFIX)

    def _uri(self, path: str) -> str:
        return f"{self._protocol}://{path}"

    def put(self, data: bytes) -> StoredObject:
        """Store `data` under its sha256. An object already there is kept only if its bytes still
        match its name; a damaged one is overwritten (the store heals on the next write)."""
        sha = hashlib.sha256(data).hexdigest()
        path = self._path(sha)
        if not self._fs.exists(path) or self._damaged(path, sha):
            self._fs.makedirs(posixpath.dirname(path), exist_ok=True)
            tmp = f"{path}.{uuid.uuid4().hex}.tmp"
            try:
                with self._fs.open(tmp, "wb") as f:
                    f.write(data)
                self._fs.mv(tmp, path)
            except OSError as exc:
                self._remove_quietly(tmp)  # a partial file would keep a full disk full
                raise StoreError(f"cannot write snapshot {sha[:12]} to {self.url}: {exc}") from exc
        return StoredObject(uri=self._uri(path), sha256=sha, bytes=len(data))

    def _remove_quietly(self, path: str) -> None:
        try:
            if self._fs.exists(path):
                self._fs.rm(path)
        except OSError:
            pass

    def check_writable(self) -> None:
        """Write a small probe object and remove it: StoreError saying why when the store cannot be
        written (read-only, full, unreachable), before any training counts on it."""
        probe = posixpath.join(self._root, "objects", f"probe-{uuid.uuid4().hex}.tmp")
        try:
            self._fs.makedirs(posixpath.dirname(probe), exist_ok=True)
            with self._fs.open(probe, "wb") as f:
                f.write(b"orch: can the store be written?\n" * 128)
        except OSError as exc:
            self._remove_quietly(probe)
            raise StoreError(f"cannot write to the snapshot store {self.url}: {exc}") from exc
        self._remove_quietly(probe)

    def _damaged(self, path: str, sha: str) -> bool:
        try:
            with self._fs.open(path, "rb") as f:
                return hashlib.sha256(f.read()).hexdigest() != sha
        except OSError:
            return True

    def verify(self, uri: str) -> str | None:
        """None when the object at `uri` is there and its bytes match its sha256, else why not."""
        try:
            self.get(uri)
        except StoreError as exc:
            return str(exc)
        except OSError as exc:
            return f"snapshot {uri} cannot be read: {exc}"
        return None

    def get(self, uri: str) -> bytes:
        expected = sha256_of_uri(uri)
        fs, path = open_filesystem(uri)
        try:
            with fs.open(path, "rb") as f:
                data = f.read()
        except FileNotFoundError as exc:
            raise StoreError(f"snapshot object missing: {uri}") from exc
        except StoreUnreachable as exc:
            raise StoreError(f"cannot read snapshot {uri}: {exc}") from exc
        actual = hashlib.sha256(data).hexdigest()
        if actual != expected:
            raise CorruptObjectError(
                f"snapshot {uri} is corrupt: its bytes hash to {actual[:12]}…, not {expected[:12]}…"
            )
        return data

    def delete(self, uri: str) -> bool:
        """Remove one object; False if it was not there. Callers check no snapshot row still names it."""
        sha256_of_uri(uri)
        fs, path = open_filesystem(uri)
        try:
            fs.rm(path)
        except FileNotFoundError:
            return False
        except OSError as exc:
            raise StoreError(f"cannot delete snapshot {uri}: {exc}") from exc
        return True

    def put_tensors(self, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> StoredObject:
        return self.put(encode_tensors(tensors, metadata))

    def get_tensors(self, uri: str) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
        data = self.get(uri)
        try:
            from safetensors.torch import load as load_safetensors

            return load_safetensors(data), _read_metadata(data)
        except Exception as exc:  # safetensors raises its own error type for anything malformed
            raise StoreError(f"snapshot {uri} is not a safetensors file: {exc}") from exc


def encode_tensors(tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> bytes:
    """safetensors bytes that depend only on ``tensors`` and ``metadata``.

    ``safetensors.save`` writes the metadata in hash-map order, which changes from call to call, so the
    same snapshot would get a new sha256 each time and a retried write would not be recognised. Here the
    header is rewritten with the metadata sorted; the tensor data is safetensors' own.
    """
    from safetensors.torch import save as save_safetensors

    data = save_safetensors({k: v.detach().contiguous().cpu() for k, v in tensors.items()})
    (header_len,) = struct.unpack("<Q", data[:8])
    entries = json.loads(data[8 : 8 + header_len])
    entries.pop("__metadata__", None)
    ordered = sorted(entries.items(), key=lambda item: item[1]["data_offsets"])
    header = {"__metadata__": dict(sorted(metadata.items())), **dict(ordered)}
    encoded = json.dumps(header, separators=(",", ":")).encode()
    encoded += b" " * (-len(encoded) % 8)  # safetensors aligns the data to 8 bytes
    return struct.pack("<Q", len(encoded)) + encoded + data[8 + header_len :]


def _read_metadata(data: bytes) -> dict[str, str]:
    (header_len,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + header_len])
    return dict(header.get("__metadata__", {}))
