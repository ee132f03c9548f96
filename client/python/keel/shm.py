"""The package's own read-only mappings of the shared memory a state sample lives in.

Why: a state's `positions` and `velocities` are numpy views of the sample, no copy. Over
iceoryx2's own mapping they would be read after iceoryx2 unmapped it: the server's
publisher moves to a bigger data segment when a load brings more particles than any scene
before, and the subscriber unmaps the old one once its last sample is handed back, so a
view kept from before the load read unmapped memory: a segfault (found from outside). So
each view is over this module's mapping of the same file instead (MAP_SHARED, so the same
bytes), which lives as long as a view of it: a kept view shows whatever the server wrote
there since, never unmapped memory.

How: the segment holding a sample's payload is found once in /proc/self/maps (its file in
/dev/shm and the offset iceoryx2 mapped it at), mapped read-only, and kept for the samples
that follow from the same publisher and scene. Where that cannot be done (no /proc, a file
already removed) the view is a copy.
"""

from __future__ import annotations

import ctypes
import mmap
import os
from typing import Any, Hashable, Optional

import numpy as np


class Segments:
    """The mappings of one subscriber's samples, re-found when `key` changes (another
    publisher, generation or particle count: where the publisher may have moved)."""

    def __init__(self) -> None:
        self.key: Hashable = None
        self.known: list = []  # (lo, hi, mmap): iceoryx2's address range and this mapping

    def doubles(self, address: int, count: int, key: Hashable) -> np.ndarray:
        """`count` doubles at `address` of a received sample, read-only, as a view of this
        module's mapping (or a copy where there is none)."""
        size = 8 * count
        if key != self.key:
            self.key, self.known = key, []
        for lo, hi, mm in self.known:
            if lo <= address and address + size <= hi:
                return _view(mm, address - lo, count)
        seg = _map(address, size)
        if seg is None:
            raw = (ctypes.c_double * count).from_address(address)
            a = np.array(raw, dtype=np.float64)
            a.flags.writeable = False
            return a
        self.known.append(seg)
        return _view(seg[2], address - seg[0], count)


def _view(mm: mmap.mmap, offset: int, count: int) -> np.ndarray:
    return np.frombuffer(mm, dtype=np.float64, count=count, offset=offset)


def _map(address: int, size: int) -> Optional[tuple]:
    """(lo, hi, mmap) of the /dev/shm file mapped at `address` in this process, covering
    `size` bytes from it; None when there is none."""
    try:
        with open("/proc/self/maps") as f:
            for line in f:
                parts = line.split(None, 5)
                lo, hi = (int(x, 16) for x in parts[0].split("-"))
                if not lo <= address < hi:
                    continue
                path = parts[5].strip() if len(parts) == 6 else ""
                if not path.startswith("/dev/shm/") or path.endswith("(deleted)"):
                    return None
                offset = int(parts[2], 16)
                fd = os.open(path, os.O_RDONLY)
                try:
                    length = min(hi - lo, os.fstat(fd).st_size - offset)
                    if address - lo + size > length:
                        return None
                    mm = mmap.mmap(fd, length, mmap.MAP_SHARED, mmap.PROT_READ, offset=offset)
                finally:
                    os.close(fd)
                return lo, lo + length, mm
    except (OSError, ValueError):
        return None
    return None


def key_of(sample: Any, generation: int, particle_count: int) -> Hashable:
    """What the segment of a state sample is kept for: its publisher, generation and count."""
    # str, not repr: the id's repr is the Python object's address, which a later sample (and
    # another publisher) may or may not share (found in review); str prints the id itself.
    try:
        publisher = str(sample.header.publisher_id)
    except Exception:
        publisher = None
    return publisher, generation, particle_count
