"""Memory budgets: work whose peak grows with what a user asks for (a render's size, a bake's or an
export's grid) estimates its peak first and refuses, with the figure, what would not fit."""
from __future__ import annotations

import os
import re

from vitrina.errors import VitrinaError

DEFAULT_SHARE = 0.5  # of the machine's RAM: room for the browser, the OS and a second job
_UNITS = {"": 1, "B": 1, "K": 2 ** 10, "M": 2 ** 20, "G": 2 ** 30, "T": 2 ** 40}


def machine_bytes() -> int:
    """Physical memory of this machine, bytes."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 8 * 2 ** 30  # a platform without sysconf: assume a small machine


def default_limit() -> int:
    return int(machine_bytes() * DEFAULT_SHARE)


def parse_size(text: str | None) -> int:
    """``"8G"``, ``"512M"``, ``"1.5GB"``, ``"2000000"`` (bytes) -> bytes; None -> the default limit."""
    if text is None:
        return default_limit()
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([KMGT]?)(?:i?B)?\s*", str(text), re.IGNORECASE)
    if not match or float(match.group(1)) <= 0:
        raise VitrinaError(f"--max-memory {text}: give a size such as 8G, 512M or 2.5GB")
    return int(float(match.group(1)) * _UNITS[match.group(2).upper()])


def human(n: float) -> str:
    for unit, size in (("TB", 2 ** 40), ("GB", 2 ** 30), ("MB", 2 ** 20), ("kB", 2 ** 10)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{int(n)} B"


def check_memory(estimate: float, limit: int, what: str, advice: str) -> None:
    """Refuse, in one line with the figures, work whose estimated peak ``estimate`` (bytes) is over ``limit``."""
    if estimate > limit:
        raise VitrinaError(f"{what} needs about {human(estimate)} of memory, over the {human(limit)} allowed "
                           f"(--max-memory; default half this machine's RAM): {advice}")
