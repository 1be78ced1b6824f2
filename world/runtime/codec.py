"""The wire's building blocks: one error type, msgpack maps with a schema version, exact
arrays, and the checks every decoder shares; and the counter of what a receiver dropped.

A message is a msgpack map with string keys: the schema version `v`, its `kind`, and its
fields; arrays travel as {dtype, shape, data} with the raw little-endian bytes, exact on a
round trip. Decoding is validation: anything wrong raises WireError, naming what is wrong.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import msgpack
import numpy as np

SCHEMA_VERSION = 1


class WireError(ValueError):
    """A key, payload or endpoint that cannot be used; the message says why."""


class StaleStepError(WireError):
    """A message of step k, which the receiver has already left (a late or resumed sender)."""

    def __init__(self, message: str, k: int) -> None:
        super().__init__(message)
        self.k = k


class Payload(Protocol):
    """bytes, or a zenoh.ZBytes (sized, copied out only after the size check)."""

    def __len__(self) -> int: ...


# Arrays

DTYPES = {"<f8": np.dtype("<f8"), "<i8": np.dtype("<i8"), "|b1": np.dtype("|b1")}
_ARRAY_KEYS = {"dtype", "shape", "data"}


def pack_array(values: np.ndarray) -> dict[str, Any]:
    """{dtype, shape, data} of a float64, int64 or bool array, little-endian, C order."""
    array = np.asarray(values)
    if not (array.dtype == DTYPES["<f8"] and array.flags.c_contiguous):  # a plan: no copy
        array = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    if array.dtype.str not in DTYPES:
        raise TypeError(f"no wire encoding for dtype {array.dtype}")  # a bug, not user input
    return {"dtype": array.dtype.str, "shape": list(array.shape), "data": array.tobytes()}


def unpack_array(
    value: Any,
    name: str,
    dtype: str,
    shape: tuple[int | None, ...],
    max_length: int = 0,
) -> np.ndarray:
    """The array in `value`, which must have exactly this dtype and shape (None: any length up
    to max_length). Returns a writable copy in a buffer of its own."""
    if type(value) is not dict or value.keys() != _ARRAY_KEYS:
        raise WireError(f"{name}: must be an array map {{dtype, shape, data}}")
    if value["dtype"] != dtype:
        raise WireError(f"{name}: dtype must be {dtype!r}, got {value['dtype']!r}")
    got = value["shape"]
    if type(got) is not list or len(got) != len(shape):
        raise WireError(f"{name}: shape must be {list(shape)}, got {got!r}")
    for have, want in zip(got, shape, strict=True):
        if type(have) is not int or not (
            have == want if want is not None else 0 <= have <= max_length
        ):
            raise WireError(f"{name}: shape must be {list(shape)}, got {got!r}")
    data = value["data"]
    if type(data) is not bytes:
        raise WireError(f"{name}: data must be bytes")
    dt = DTYPES[dtype]
    if len(data) != math.prod(got) * dt.itemsize:
        raise WireError(f"{name}: {len(data)} bytes do not fill shape {got}")
    if dtype == "|b1" and data.strip(b"\x00\x01"):
        raise WireError(f"{name}: booleans must be bytes 0 or 1")
    return np.frombuffer(bytearray(data), dtype=dt).reshape(got)  # writable, its own buffer


# Decoding helpers

_PACKERS = threading.local()  # a msgpack.Packer per thread (one Packer is not thread-safe)


def pack_message(fields: dict[str, Any]) -> bytes:
    packer = getattr(_PACKERS, "packer", None)
    if packer is None:
        packer = _PACKERS.packer = msgpack.Packer(use_bin_type=True)
    return packer.pack({"v": SCHEMA_VERSION, **fields})


def refuse_ext(code: int, data: bytes) -> Any:
    raise WireError(f"msgpack extension type {code} is not part of the schema")


def open_map(
    payload: Payload,
    kind: str,
    fields: Sequence[str],
    max_bytes: int,
    *,
    optional: Sequence[str] = (),
) -> dict[str, Any]:
    """The map of a payload of `kind` with exactly `fields` (plus v, kind and any of
    `optional`)."""
    size = len(payload)
    if size > max_bytes:
        raise WireError(f"payload of {size} bytes exceeds the {max_bytes}-byte cap of a {kind}")
    data = payload if isinstance(payload, bytes) else payload_bytes(payload)
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=refuse_ext)
    except WireError:
        raise
    except Exception as exc:  # msgpack raises half a dozen types for malformed input
        raise WireError(f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(msg, dict):
        raise WireError(f"must be a map, got {type(msg).__name__}")
    version = msg.get("v")
    if type(version) is not int or version != SCHEMA_VERSION:
        raise WireError(f"schema version {version!r}, expected {SCHEMA_VERSION}")
    if msg.get("kind") != kind:
        raise WireError(f"kind {msg.get('kind')!r} on a {kind} key")
    expected = {"v", "kind", *fields, *(name for name in optional if name in msg)}
    if msg.keys() != expected:
        missing, extra = sorted(expected - set(msg)), sorted(set(msg) - expected)
        raise WireError(f"{kind}: missing fields {missing}, unknown fields {extra}")
    return msg


def payload_bytes(payload: Any) -> bytes:
    to_bytes: Callable[[], bytes] | None = getattr(payload, "to_bytes", None)
    if to_bytes is not None:
        return to_bytes()
    if isinstance(payload, (bytearray, memoryview)):
        return bytes(payload)
    raise WireError(f"payload must be bytes, got {type(payload).__name__}")


def check_sender(msg: dict[str, Any], expected: int | str) -> None:
    sender = msg["sender"]
    if type(sender) is not type(expected) or sender != expected:
        raise WireError(f"sender {sender!r} on the key of {expected!r}")


def read_int(msg: dict[str, Any], key: str, lo: int, hi: int) -> int:
    value = msg[key]
    if type(value) is not int:
        raise WireError(f"{key}: must be an integer, got {type(value).__name__}")
    if not lo <= value <= hi:
        raise WireError(f"{key}: must be in [{lo}, {hi}], got {value}")
    return value


def read_float(
    msg: dict[str, Any], key: str, lo: float, *, allow_inf: bool = False, allow_nan: bool = False
) -> float:
    value = msg[key]
    if type(value) is not float:
        raise WireError(f"{key}: must be a float, got {type(value).__name__}")
    if allow_nan and math.isnan(value):  # a table field's "not computed"
        return value
    if math.isnan(value) or (math.isinf(value) and not allow_inf) or value < lo:
        raise WireError(f"{key}: must be {'' if allow_inf else 'finite and '}>= {lo}, got {value}")
    return value


def read_bool(msg: dict[str, Any], key: str) -> bool:
    value = msg[key]
    if type(value) is not bool:
        raise WireError(f"{key}: must be true or false, got {type(value).__name__}")
    return value


def read_step(msg: dict[str, Any], last: int, expected: int, *, ahead: int = 0) -> int:
    k = read_int(msg, "k", 0, last)
    if k < expected:
        raise StaleStepError(f"stale: step {k}, expected {expected}", k)
    if k > expected + ahead:
        raise WireError(f"ahead: step {k}, expected {expected}")
    return k


def check_finite(values: np.ndarray, name: str) -> None:
    if not np.isfinite(values).all():
        raise WireError(f"{name}: must be finite")


# Dropping bad payloads


class DropCounter:
    """Payloads one process dropped, counted per source. A bad one is logged once per source; a
    stale one (of a step the receiver has left) is only counted: in realtime every step ends
    with neighbours' messages in flight, and a resumed process sends a few."""

    def __init__(self, logger: logging.Logger) -> None:
        self.logger = logger
        self.total = 0
        self.bad = 0  # of total, those not merely stale
        self.by_source: dict[str, int] = {}
        self._logged: set[str] = set()

    def drop(self, source: str, error: WireError) -> None:
        self.total += 1
        self.by_source[source] = self.by_source.get(source, 0) + 1
        if isinstance(error, StaleStepError):
            return
        self.bad += 1
        if source not in self._logged:
            self._logged.add(source)
            self.logger.warning(
                "dropped a bad payload on %s: %s (further ones from it counted silently)",
                source,
                error,
            )

    def summary(self) -> str:
        parts = ", ".join(f"{source}: {n}" for source, n in sorted(self.by_source.items()))
        return (
            f"dropped {self.bad} bad and {self.total - self.bad} stale payloads ({parts or 'none'})"
        )
