"""Independent reference for mocapd's active-marker code book (engine/src/track/active.rs).

Enumerates, in increasing numeric order, every L-bit word (bit i = frame phase i) with L - z on
bits, no two cyclically adjacent off bits, and a cyclic run of at least 3 on bits, and keeps each
word at Hamming distance >= 4 from all words kept before (the lexicode of Conway and Sloane, 1986).
Written from that definition alone, by brute force over all 2^L integers, without the engine's
Gosper enumeration or run tricks.

Usage: active_lexicode.py L [L ...] -> JSON {"L": [words...], ...} on stdout.
"""
import json
import sys


def cyclic_runs(bits, value):
    """Lengths of the cyclic runs of `value` in the list `bits`."""
    n = len(bits)
    if all(b == value for b in bits):
        return [n]
    # Rotate so the list starts right after a bit that differs.
    start = next(i for i in range(n) if bits[i] != value) + 1
    rot = bits[start:] + bits[:start]
    runs, run = [], 0
    for b in rot:
        if b == value:
            run += 1
        else:
            if run:
                runs.append(run)
            run = 0
    if run:
        runs.append(run)
    return runs


def book(length):
    off = (length + 4) // 4
    kept = []
    for x in range(1 << length):
        bits = [(x >> i) & 1 for i in range(length)]
        if sum(bits) != length - off:
            continue
        if max(cyclic_runs(bits, 0), default=0) > 1:
            continue
        if max(cyclic_runs(bits, 1), default=0) < 3:
            continue
        if all(bin(x ^ y).count("1") >= 4 for y in kept):
            kept.append(x)
    return kept


if __name__ == "__main__":
    print(json.dumps({a: book(int(a)) for a in sys.argv[1:]}))
