"""Seeded mutations of a valid file, for fuzz tests of the readers (any format).

``mutate(data, rng)`` applies one to three edits chosen by ``rng`` (a ``random.Random``): bit
flips, a truncation, inserted or deleted bytes, a duplicated slice, or a number in the file
replaced by a hostile one (negative, zero, huge, past 64 bits).  Same seed, same bytes.
"""

from __future__ import annotations

import random
import re

HOSTILE_NUMBERS = (b"-1", b"0", b"1", b"-2147483648", b"2147483647", b"4294967295", b"65536",
                   b"99999999999999999999", b"1e309", b"nan", b"3.5", b"-0")
_NUMBER = re.compile(rb"-?\d+(?:\.\d+)?")


def _flip(d: bytearray, rng):
    if d:
        i = rng.randrange(len(d))
        d[i] ^= 1 << rng.randrange(8)


def _set_byte(d: bytearray, rng):
    if d:
        d[rng.randrange(len(d))] = rng.choice((0x00, 0x7F, 0x80, 0xFF, 0x0A, 0x20))


def _truncate(d: bytearray, rng):
    del d[rng.randrange(len(d) + 1):]


def _insert(d: bytearray, rng):
    i = rng.randrange(len(d) + 1)
    d[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))


def _delete(d: bytearray, rng):
    if d:
        i = rng.randrange(len(d))
        del d[i:i + rng.randint(1, 16)]


def _duplicate(d: bytearray, rng):
    if d:
        i = rng.randrange(len(d))
        j = min(len(d), i + rng.randint(1, 64))
        d[j:j] = d[i:j]


def _edit_number(d: bytearray, rng):
    spans = [m.span() for m in _NUMBER.finditer(bytes(d[:4096]))]
    if not spans:
        return _set_byte(d, rng)
    a, b = rng.choice(spans)
    d[a:b] = rng.choice(HOSTILE_NUMBERS)


def _edit_binary_int(d: bytearray, rng):
    """Overwrite four aligned-or-not bytes with a hostile 32-bit value (counts in binary bodies)."""
    if len(d) >= 4:
        i = rng.randrange(len(d) - 3)
        d[i:i + 4] = rng.choice((b"\xff\xff\xff\xff", b"\x00\x00\x00\x80", b"\xff\xff\xff\x7f", b"\x00\x00\x00\x00"))


MUTATIONS = (_flip, _set_byte, _truncate, _insert, _delete, _duplicate, _edit_number, _edit_binary_int)


def mutate(data: bytes, rng: random.Random) -> bytes:
    """``data`` with one to three random edits (see the module docstring)."""
    d = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        rng.choice(MUTATIONS)(d, rng)
    return bytes(d)
