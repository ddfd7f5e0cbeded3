"""Folders of numbered image files (000000.png, 000001.png, ...)."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

from ..errors import InputError, TwistcapWarning

_NUMBERED = re.compile(r"^(\d+)\.(png|jpg|jpeg)$", re.IGNORECASE)


def list_numbered(folder: Path, extensions: tuple[str, ...]) -> dict[int, Path]:
    """Map frame number -> file for the numbered images in ``folder`` (other files are ignored)."""
    if not folder.is_dir():
        raise InputError(f"{folder}: folder not found")
    found: dict[int, Path] = {}
    for entry in folder.iterdir():
        match = _NUMBERED.match(entry.name)
        if not match or match.group(2).lower() not in extensions:
            continue
        number = int(match.group(1))
        if number in found:
            raise InputError(f"{folder}: frame {number} exists twice ({found[number].name}, {entry.name})")
        found[number] = entry
    if not found:
        raise InputError(f"{folder}: no numbered images ({'/'.join(extensions)}) in folder")
    return dict(sorted(found.items()))


def match_numbered(first: dict[int, Path], second: dict[int, Path], first_name: str, second_name: str) -> list[int]:
    """Frame numbers present in both folders; a frame in only one of them is an error."""
    only_first = sorted(set(first) - set(second))
    only_second = sorted(set(second) - set(first))
    if only_first:
        raise InputError(f"{first[only_first[0]]}: no matching {second_name} image "
                         f"({len(only_first)} {first_name} frame(s) without {second_name})")
    if only_second:
        raise InputError(f"{second[only_second[0]]}: no matching {first_name} image "
                         f"({len(only_second)} {second_name} frame(s) without {first_name})")
    return sorted(first)


def check_gaps(numbers: list[int], folder: Path, *, strict: bool) -> None:
    """Warn (or, with ``strict``, fail) when frame numbers are not consecutive."""
    gaps = [(a, b) for a, b in zip(numbers, numbers[1:]) if b != a + 1]
    if not gaps:
        return
    missing = sum(b - a - 1 for a, b in gaps)
    a, b = gaps[0]
    message = (f"{folder}: frame numbers jump from {a} to {b}; {missing} frame(s) missing in {len(gaps)} gap(s)")
    if strict:
        raise InputError(message + " (strict frame numbering)")
    warnings.warn(message + "; continuing with the frames present", TwistcapWarning, stacklevel=3)
