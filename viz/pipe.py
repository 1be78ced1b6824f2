"""Length-prefixed frames on a byte stream: how an in-process run feeds its logger child.

The frames carry the wire module's own messages (a scenario first, then telemetry), so the child
decodes and validates them exactly as it does what the world publishes on Zenoh.
"""

from __future__ import annotations

import struct
from typing import BinaryIO

_LENGTH = struct.Struct(">I")
MAX_FRAME_BYTES = 64 << 20


class FrameError(ValueError):
    """A frame that cannot be read: cut short, or longer than the cap."""


def write_frame(stream: BinaryIO, payload: bytes) -> None:
    stream.write(_LENGTH.pack(len(payload)) + payload)


def read_frame(stream: BinaryIO, max_bytes: int = MAX_FRAME_BYTES) -> bytes | None:
    """The next frame's payload; None at a clean end of stream (between frames).

    stream may be unbuffered (short reads are completed here).
    """
    header = _read_exactly(stream, _LENGTH.size)
    if not header:
        return None
    if len(header) < _LENGTH.size:
        raise FrameError(f"stream ended inside a frame header ({len(header)} bytes)")
    (size,) = _LENGTH.unpack(header)
    if size > max_bytes:
        raise FrameError(f"frame of {size} bytes exceeds the {max_bytes}-byte cap")
    payload = _read_exactly(stream, size)
    if len(payload) < size:
        raise FrameError(f"stream ended inside a frame ({len(payload)} of {size} bytes)")
    return payload


def _read_exactly(stream: BinaryIO, size: int) -> bytes:
    """size bytes, or fewer only at the end of the stream."""
    parts: list[bytes] = []
    missing = size
    while missing > 0:
        part = stream.read(missing)
        if not part:
            break
        parts.append(part)
        missing -= len(part)
    return b"".join(parts)
