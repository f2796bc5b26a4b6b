"""CPU time and memory of a process and its descendants, read from Linux's /proc.

The web app runs each pybullet game in a child process (forked by a forkserver, so a
grandchild of the server): a figure for "the server" must add them in. Memory is given
as RSS (each process's resident pages, shared ones counted in every process) and as PSS
(shared pages split between the processes sharing them), which sums honestly.
"""

from __future__ import annotations

import os
from pathlib import Path


def proc_cpu_seconds(pid: int, with_reaped_children: bool = False) -> float:
    """User + system CPU seconds of ``pid`` (plus its exited, reaped children if asked)."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    ticks = int(fields[11]) + int(fields[12])
    if with_reaped_children:
        ticks += int(fields[13]) + int(fields[14])
    return ticks / os.sysconf("SC_CLK_TCK")


def proc_status(pid: int) -> dict[str, int]:
    """RSS (kB) and thread count from /proc/PID/status."""
    out = {}
    with open(f"/proc/{pid}/status", encoding="ascii") as fh:
        for line in fh:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "Threads"):
                out[key] = int(value.split()[0])
    return out


def _parent(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            return int(fh.read().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return None  # gone while we looked


def descendants(pid: int) -> list[int]:
    """Every live process below ``pid`` (children, grandchildren, ...)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            parent = _parent(int(entry.name))
            if parent is not None:
                children.setdefault(parent, []).append(int(entry.name))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def tree_cpu_seconds(pid: int) -> float:
    """CPU seconds of ``pid`` and all its descendants, live or exited.

    A process's reaped-children times hold exactly its exited children (the live ones are
    counted in their own entries), so nothing is counted twice.
    """
    total = 0.0
    for p in [pid, *descendants(pid)]:
        try:
            total += proc_cpu_seconds(p, with_reaped_children=True)
        except (OSError, ValueError):
            pass  # exited between the listing and the read
    return total


def _pss_kb(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/smaps_rollup", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def tree_memory(pid: int) -> dict[str, float]:
    """``rss_mb`` and ``pss_mb`` summed over ``pid`` and its descendants, and ``processes``."""
    rss = pss = 0
    procs = [pid, *descendants(pid)]
    counted = 0
    for p in procs:
        try:
            rss += proc_status(p).get("VmRSS", 0)
        except (OSError, ValueError):
            continue
        counted += 1
        pss += _pss_kb(p) or 0
    return {"rss_mb": round(rss / 1024, 1), "pss_mb": round(pss / 1024, 1), "processes": counted}
