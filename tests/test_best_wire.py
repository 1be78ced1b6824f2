"""BestWire: encode_best's bytes, and decode_best's answers, from the bytes built once a step."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from test_wire import BAD_BESTS, LIMITS, LOOKALIKE_BESTS, N, best_fields, plan, raw

from world.runtime import wire as wire_module
from world.runtime.codec import StaleStepError, WireError
from world.runtime.wire import BestWire, Limits, decode_best, encode_best


def test_encode_writes_encode_bests_bytes() -> None:
    limits = Limits(
        robots=400,
        horizon_steps=N,
        generations=300,
        steps=100_000,
        v_max_mps=1.0,
        omega_max_radps=1.0,
    )
    wire = BestWire(limits)
    rng = np.random.default_rng(0)
    for k in (0, 1, 127, 128, 255, 256, 70_000):
        for number in (0, 1, 127, 128, 255, 256, 300):
            for robot in (0, 1, 127, 128, 399):
                sent = rng.random((N, 2))
                assert wire.encode(k, number, robot, sent) == encode_best(k, number, robot, sent)
    strided = rng.random((N, 4))[:, ::2]  # not contiguous: encode_best's own path
    assert wire.encode(3, 2, 1, strided) == encode_best(3, 2, 1, strided)


def _answer(call):
    try:
        best = call()
    except WireError as exc:
        return ("refused", type(exc).__name__, str(exc))
    return (best.k, best.number, best.robot, best.plan.tobytes(), best.plan.flags.writeable)


PAYLOADS = [
    *(payload for _, payload in LOOKALIKE_BESTS),
    *(payload for _, payload, _ in BAD_BESTS),
    *(encode_best(k, number, 1, plan(k + number)) for k in (1, 2, 3, 4) for number in range(4)),
    encode_best(2, 1, 0, plan()),  # another sender
    raw(**best_fields(l=msgpack.ExtType(1, b""))),
    raw(**best_fields(l=1)).replace(b"\xa1l\x01", b"\xa1l\xcc\x01"),  # 1 as a uint8
    raw(**best_fields(k=2)).replace(b"\xa1k\x02", b"\xa1k\xd0\x02"),  # 2 as an int8
    encode_best(2, 1, 1, plan())[:-1],
    encode_best(2, 1, 1, plan()) + b"\x00",
    # Of the step before (stale, refused before the number or the plan is read) and their
    # lookalikes: a number out of range or in another form, a plan out of its box or NaN.
    *(encode_best(1, number, 1, plan()) for number in (0, 3, 4, 127, 128, 255)),
    encode_best(1, 1, 1, np.full((N, 2), np.nan)),
    encode_best(1, 1, 1, plan() + 9.0),
    encode_best(1, 1, 0, plan()),
    encode_best(0, 1, 1, plan()),
    raw(**best_fields(k=1, l=1)).replace(b"\xa1l\x01", b"\xa1l\xcc\x01"),
    raw(**best_fields(k=1, l=1)).replace(b"\xa1l\x01", b"\xa1l\xcd\x00\x01"),
    raw(**best_fields(k=1, l=1.0)),
    encode_best(1, 1, 1, plan())[:-1],
    encode_best(1, 1, 1, plan()) + b"\x00",
]


@pytest.mark.parametrize("ahead", [0, 1])
@pytest.mark.parametrize("numbers", [range(1, 3), range(0, 4)])
def test_decode_answers_as_decode_best(ahead: int, numbers: range) -> None:
    wire = BestWire(LIMITS)
    args = {"robot": 1, "step": 2, "numbers": numbers, "ahead": ahead}
    for payload in PAYLOADS:
        mine = _answer(lambda p=payload: wire.decode(p, **args))
        theirs = _answer(lambda p=payload: decode_best(p, limits=LIMITS, **args))
        assert mine == theirs, payload


def test_a_best_of_the_step_before_is_refused_without_decode_best(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """In real time neighbours still refining a step send many of its bests after it ends."""
    wire = BestWire(LIMITS)
    monkeypatch.setattr(wire_module, "decode_best", None)  # any call would fail
    with pytest.raises(StaleStepError, match="stale: step 1, expected 2"):
        wire.decode(wire.encode(1, 3, 1, plan()), robot=1, step=2, numbers=range(0, 4), ahead=1)


def test_a_well_formed_best_takes_the_matched_bytes() -> None:
    """Not every best through decode_best's own paths: the ones BestWire writes match."""
    wire = BestWire(LIMITS)
    payload = wire.encode(3, 2, 1, plan())
    best = wire._matched(payload, 1, 2, range(1, 3), 1)
    assert best is not None and (best.k, best.number) == (3, 2)
