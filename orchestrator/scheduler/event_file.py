"""TensorBoard's event files, written in this thread with nothing but the standard library.

An event file is a sequence of TFRecords (length, masked CRC-32C of the length, the bytes, masked
CRC-32C of the bytes), each an `Event` protocol buffer: the file's version first, then summaries of
scalars and restart markers. tensorboardX writes the same bytes, but importing it imports torch, which
the scheduler's process otherwise never needs; the few messages written here are encoded by hand.
"""

from __future__ import annotations

import os
import socket
import struct
import time
from collections.abc import Mapping
from pathlib import Path

FILE_VERSION = "brain.Event:2"
SESSION_START = 1
"""`SessionLog.START`: TensorBoard hides the steps from this event's on that came before it"""


def _crc32c_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x82F63B78 if crc & 1 else crc >> 1  # Castagnoli, reflected
        table.append(crc)
    return table


_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    crc = 0xFFFFFFFF
    for byte in data:
        crc = _TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
    """The CRC as TFRecord stores it (rotated and offset, so that CRCs of CRCs stay informative)."""
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def record(data: bytes) -> bytes:
    """One TFRecord holding `data`."""
    header = struct.pack("<Q", len(data))
    return header + struct.pack("<I", masked_crc32c(header)) + data + struct.pack("<I", masked_crc32c(data))


# --- the protocol buffers (tensorboard/compat/proto: event.proto, summary.proto) --------------------


def _varint(value: int) -> bytes:
    value &= 0xFFFFFFFFFFFFFFFF  # an int64's two's complement, as protobuf encodes a negative one
    out = bytearray()
    while True:
        low, value = value & 0x7F, value >> 7
        if value:
            out.append(low | 0x80)
        else:
            out.append(low)
            return bytes(out)


def _field(number: int, wire_type: int) -> bytes:
    return _varint(number << 3 | wire_type)


def _length_delimited(number: int, payload: bytes) -> bytes:
    return _field(number, 2) + _varint(len(payload)) + payload


def event(wall_time: float, step: int, *, what: bytes) -> bytes:
    """An `Event`: wall_time (1, double), step (2, int64), and one field of its `what` (encoded). A
    zero is left out, as protobuf leaves out a field at its default (`what`'s fields, a oneof, never)."""
    time_field = _field(1, 1) + struct.pack("<d", wall_time) if wall_time else b""
    step_field = _field(2, 0) + _varint(step) if step else b""
    return time_field + step_field + what


def file_version() -> bytes:
    return _length_delimited(3, FILE_VERSION.encode())


def scalar_summary(values: Mapping[str, float]) -> bytes:
    """`Event.summary` (5): a `Summary` of one `Value` (1) per tag: tag (1), simple_value (2, float)."""
    summary = b"".join(
        _length_delimited(1, _length_delimited(1, tag.encode()) + _field(2, 5) + struct.pack("<f", v))
        for tag, v in values.items()
    )
    return _length_delimited(5, summary)


def session_start() -> bytes:
    """`Event.session_log` (7): a `SessionLog` whose status (1) is START."""
    return _length_delimited(7, _field(1, 0) + _varint(SESSION_START))


class EventFile:
    """One event file in a folder, written synchronously (an error is the caller's to catch)."""

    def __init__(self, folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        # named as TensorBoard's writers name them; the suffix keeps two files opened in one second
        # apart, and in the order they were opened (TensorBoard reads a folder by file name)
        stamp = int(time.time())
        name = f"events.out.tfevents.{stamp:010d}.{socket.gethostname()}.{time.time_ns()}.{os.getpid()}"
        self.path = folder / name
        self._file = open(self.path, "ab")
        self._write(event(time.time(), 0, what=file_version()))

    def _write(self, data: bytes) -> None:
        self._file.write(record(data))

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        """One event at `step` with a scalar per tag."""
        self._write(event(time.time(), step, what=scalar_summary(values)))

    def restart_at(self, step: int) -> None:
        """TensorBoard's restart marker (what `SummaryWriter(purge_step=step)` writes): the folder's
        events of steps from `step` on that were written before it are not shown."""
        self._write(event(time.time(), step, what=session_start()))

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()
