"""The memory budget: the largest allocations of a piece of work, estimated before it starts,
against a limit (issue 32).

A size that does not fit (a window of 10^5 steps, a batch of 10^9, a network 10^6 wide, an
``.npz`` member whose header declares 20 GiB) is refused with one line naming what is too big,
its estimate and the limit, before any of that memory is touched - never the OOM killer. The
limit is :data:`DEFAULT_FRACTION` of this machine's memory, or ``D2T2_MEMORY_LIMIT_GB``.

Torch-free: the dataset loaders read it too.
"""

from __future__ import annotations

import os

from d2t2.errors import ConfigError

#: the share of the machine's physical memory one piece of work may plan to use
DEFAULT_FRACTION = 0.8
LIMIT_VARIABLE = "D2T2_MEMORY_LIMIT_GB"
GIB = 2**30


def physical_memory() -> int:
    """Bytes of physical memory (POSIX), 0 where the system does not say."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 0


def memory_limit() -> int:
    """The budget in bytes: ``D2T2_MEMORY_LIMIT_GB`` if set, else a share of the machine's."""
    text = os.environ.get(LIMIT_VARIABLE)
    if text:
        try:
            gb = float(text)
        except ValueError:
            gb = -1.0
        if not gb > 0:
            raise ConfigError(f"{LIMIT_VARIABLE}={text!r}: must be a positive number of GiB")
        return int(gb * GIB)
    total = physical_memory()
    return int(total * DEFAULT_FRACTION) if total else 2**62


def describe(n_bytes: float) -> str:
    """A byte count for people: ``3.2 GiB``, ``512 MiB``."""
    for unit, size in (("TiB", 2**40), ("GiB", GIB), ("MiB", 2**20)):
        if n_bytes >= size:
            return f"{n_bytes / size:.3g} {unit}"
    return f"{int(n_bytes)} bytes"


def over_budget(estimates: dict[str, float]) -> str | None:
    """Why ``estimates`` (what -> bytes) do not fit the budget, naming the largest; else
    None."""
    total, limit = sum(estimates.values()), memory_limit()
    if total <= limit:
        return None
    largest = max(estimates, key=estimates.get)
    return (
        f"needs ~{describe(total)} of memory ({largest}: ~{describe(estimates[largest])}), "
        f"beyond the limit of {describe(limit)} (raise it with {LIMIT_VARIABLE})"
    )


__all__ = ["DEFAULT_FRACTION", "LIMIT_VARIABLE", "describe", "memory_limit", "over_budget"]
