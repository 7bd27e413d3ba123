"""Sequence selections on the command line: one syntax for every ``--sequences`` option.

A spec is a comma-separated list of sequence numbers and inclusive ranges, e.g. ``"00-09"``,
``"10"``, ``"0,2,5-7"`` or ``"08, 00-01"``; numbers are 0..99 (SemanticKITTI sequence folders
are two-digit names). Repeats are dropped and the result is sorted.
"""

from __future__ import annotations

__all__ = ["parse_sequence_numbers", "parse_sequences", "MAX_SEQUENCE"]

MAX_SEQUENCE = 99


def parse_sequence_numbers(spec: str, option: str = "--sequences") -> list[int]:
    """``"00-03,08"`` -> ``[0, 1, 2, 3, 8]``: sorted unique sequence numbers.

    Raises ``ValueError`` starting with ``option`` (the flag the spec came from) for a part
    that is not a number or range, a reversed range, a number above ``MAX_SEQUENCE``, or a spec
    that names no sequence.
    """
    out: set[int] = set()
    for part in str(spec).split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise ValueError(
                f"{option}: {part!r} is not a sequence number or range like 00-09"
            ) from None
        if not 0 <= a <= b <= MAX_SEQUENCE:
            raise ValueError(f"{option}: bad range {part!r} (want a range within 00-99)")
        out.update(range(a, b + 1))
    if not out:
        raise ValueError(f"{option}: no sequence in {spec!r}")
    return sorted(out)


def parse_sequences(spec: str, option: str = "--sequences") -> list[str]:
    """``"00-03,08"`` -> ``["00", "01", "02", "03", "08"]``: the sequences' folder names."""
    return [f"{n:02d}" for n in parse_sequence_numbers(spec, option)]
