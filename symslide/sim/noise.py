"""Counter-based Gaussian noise: draw k of a stream is a pure function of (key, k).

The sensors of both closed-loop backends draw from it, so a seeded run is the same run in
Python and in C (``csrc/closed_loop.c`` implements the same arithmetic):

    key     = mix(mix(seed) xor crc32(tag))                  one stream per (seed, block)
    u(j)    = ((mix(key + (j + 1) * gamma) >> 11) + 1/2) / 2^53      in (0, 1), j = 0, 1, ...
    n(2i)   = sqrt(-2 ln u(2i)) cos(2 pi u(2i + 1))              Box-Muller on the pair i
    n(2i+1) = sqrt(-2 ln u(2i)) sin(2 pi u(2i + 1))

with mix the SplitMix64 finalizer and gamma = 0x9E3779B97F4A7C15 (all arithmetic modulo 2^64).
The transcendental functions are libm's (``math``), as the compiled loop calls them.
"""

from __future__ import annotations

import math
import zlib

import numpy as np

__all__ = ["CounterNormal", "stream_key", "normal_at"]

_MASK = (1 << 64) - 1
_GAMMA = 0x9E3779B97F4A7C15
_TWO_PI = 6.283185307179586
_INV_2_53 = 1.0 / 9007199254740992.0


def _mix(z: int) -> int:
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
    return z ^ (z >> 31)


def stream_key(seed: int, tag: str) -> int:
    """Return the 64-bit key of the stream of block ``tag`` under ``seed`` (an integer >= 0)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
    return _mix(_mix(int(seed) & _MASK) ^ zlib.crc32(tag.encode()))


def _uniform(key: int, j: int) -> float:
    return ((_mix((key + (j + 1) * _GAMMA) & _MASK) >> 11) + 0.5) * _INV_2_53


def normal_at(key: int, k: int) -> float:
    """Draw ``k`` (>= 0) of the stream ``key``."""
    pair = k >> 1
    r = math.sqrt(-2.0 * math.log(_uniform(key, 2 * pair)))
    angle = _TWO_PI * _uniform(key, 2 * pair + 1)
    return r * (math.cos(angle) if k % 2 == 0 else math.sin(angle))


class CounterNormal:
    """A standard normal stream with a draw counter.

    ``standard_normal(n)`` returns draws
    counter .. counter + n - 1 and advances the counter; ``reset()`` starts it again.

    Parameters
    ----------
    seed : int
        The run's seed (>= 0).
    tag : str
        The block's name: blocks given the same seed draw independent streams.
    """

    def __init__(self, seed: int, tag: str):
        self.seed, self.tag = int(seed), tag
        self.key = stream_key(seed, tag)
        self.counter = 0

    def reset(self) -> None:
        """Start the stream again from draw 0."""
        self.counter = 0

    def standard_normal(self, n: int) -> np.ndarray:
        """Return the next ``n`` draws and advance the counter."""
        start = self.counter
        self.counter += int(n)
        return np.array([normal_at(self.key, start + i) for i in range(int(n))])
