"""Robots' random streams drawn in compiled code, bit for bit those of numpy's `Generator.random`.

A robot's stream is a `np.random.Generator` on PCG64 (`agents.mpc.solver.robot_rng`). Drawing
CCPSO's R1 and R2 through it costs the interpreter a call and a fresh array every generation;
`draw_uniform` draws the same doubles from the generator's state copied into an array, and
`stream_states` / `store_stream_states` move that state between the two, so a search can draw in
compiled code and leave each generator where its own draws would have.
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

# PCG64's 128-bit LCG multiplier (numpy/random/src/pcg64/pcg64.h, PCG_DEFAULT_MULTIPLIER_128)
_MULTIPLIER = (2549297995355413924 << 64) | 4865540595714422341
_LOW_64 = (1 << 64) - 1
# numpy's next_double: the top 53 of 64 bits, times 2**-53
_TO_UNIT = 1.0 / 9007199254740992.0


@intrinsic
def _lcg_step(typingctx, state_hi, state_lo, inc_hi, inc_lo):
    """PCG64's state step, (state * multiplier + inc) mod 2**128, on 64-bit halves (high, low)."""
    u64 = types.uint64
    sig = types.UniTuple(u64, 2)(u64, u64, u64, u64)

    def codegen(context, builder, signature, args):
        wide, narrow = ir.IntType(128), ir.IntType(64)
        sixty_four = ir.Constant(wide, 64)

        def joined(high, low):
            return builder.or_(
                builder.shl(builder.zext(high, wide), sixty_four), builder.zext(low, wide)
            )

        state, inc = joined(*args[0:2]), joined(*args[2:4])
        new = builder.add(builder.mul(state, ir.Constant(wide, _MULTIPLIER)), inc)
        high = builder.trunc(builder.lshr(new, sixty_four), narrow)
        return context.make_tuple(
            builder, signature.return_type, [high, builder.trunc(new, narrow)]
        )

    return sig, codegen


@njit(cache=True, inline="always")
def _unit(high, low):
    """numpy's next_double of a PCG64 state just stepped: the XSL-RR output's top 53 bits."""
    mixed = high ^ low
    rot = high >> np.uint64(58)
    word = (mixed >> rot) | (mixed << ((np.uint64(64) - rot) & np.uint64(63)))
    # below 2**53, so exact as a signed integer, which converts in one instruction
    return np.float64(np.int64(word >> np.uint64(11))) * _TO_UNIT


@njit(cache=True)
def draw_uniform(streams, out):
    """Fill row b of out (B, ...) C-contiguous float64 with uniform [0, 1) doubles from stream b
    of streams (B, 4) uint64 [state high, state low, inc high, inc low], advancing it: the bits
    and the order of `rng.random(out[b].shape)`."""
    for b in range(out.shape[0]):
        flat = out[b].ravel()
        high, low, inc_hi, inc_lo = streams[b, 0], streams[b, 1], streams[b, 2], streams[b, 3]
        for i in range(flat.size):
            high, low = _lcg_step(high, low, inc_hi, inc_lo)
            flat[i] = _unit(high, low)
        streams[b, 0] = high
        streams[b, 1] = low


def _pcg64_state(rng: np.random.Generator) -> dict:
    state = rng.bit_generator.state
    if state["bit_generator"] != "PCG64":
        raise ValueError(f"a robot's stream must be PCG64, not {state['bit_generator']}")
    return state


def stream_states(rngs: list[np.random.Generator]) -> np.ndarray:
    """The generators' PCG64 states as draw_uniform takes them: (B, 4) uint64."""
    rows = []
    for rng in rngs:
        pcg = _pcg64_state(rng)["state"]
        state, inc = pcg["state"], pcg["inc"]
        rows.append([state >> 64, state & _LOW_64, inc >> 64, inc & _LOW_64])
    return np.array(rows, dtype=np.uint64).reshape(len(rngs), 4)


def store_stream_states(rngs: list[np.random.Generator], streams: np.ndarray) -> None:
    """Set each generator to its row of streams (B, 4), as if it had drawn what they drew."""
    for rng, (high, low, _, _) in zip(rngs, streams.tolist(), strict=True):
        state = _pcg64_state(rng)
        state["state"]["state"] = (high << 64) | low
        rng.bit_generator.state = state
