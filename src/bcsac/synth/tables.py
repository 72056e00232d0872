"""Per-step lookup of who is ahead of / behind whom in each lane (sort once, search many)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LaneTable", "GROUP_KEY"]

GROUP_KEY = 1.0e5
"""Stride of the combined ``group * KEY + s`` key (longer than any carriageway)."""


@dataclass(frozen=True)
class LaneTable:
    """Entries ``(group, s)`` sorted by lane group then arc length, with a sentinel row at ``E``.

    A group is ``carriageway * (n_lanes + 1) + lane``. ``E`` entries; payload arrays have ``E + 1``
    rows (the sentinel: ``rear = +inf``, ``front = -inf``, ``v = 0``, ``owner = -1``).
    """

    key: np.ndarray
    """(E,) float64, ascending."""
    group: np.ndarray
    """(E + 1,) int64 (sentinel -1)."""
    rear_m: np.ndarray
    """(E + 1,) float64: back end of each entry along ``s`` (what a follower's gap ends at)."""
    front_m: np.ndarray
    """(E + 1,) float64: front end (what a leader's gap starts at)."""
    v_mps: np.ndarray
    """(E + 1,) float64: speed along ``s``."""
    owner: np.ndarray
    """(E + 1,) int64: slot of the mover, -1 for obstacles."""
    wrap_m: np.ndarray
    """(G,) float64: lap length of each group (``inf`` on open carriageways)."""

    @staticmethod
    def build(
        group: np.ndarray,
        s_m: np.ndarray,
        half_len_m: np.ndarray,
        v_mps: np.ndarray,
        owner: np.ndarray,
        wrap_m: np.ndarray,
    ) -> LaneTable:
        """Sort (E,) entries; ``s`` must already be wrapped into ``[0, wrap)``."""
        key = group * GROUP_KEY + s_m
        order = np.argsort(key, kind="stable")
        s = s_m[order]
        h = half_len_m[order]
        return LaneTable(
            key=key[order],
            group=np.append(group[order], -1),
            rear_m=np.append(s - h, np.inf),
            front_m=np.append(s + h, -np.inf),
            v_mps=np.append(v_mps[order], 0.0),
            owner=np.append(owner[order], -1),
            wrap_m=wrap_m,
        )

    @property
    def size(self) -> int:
        return int(self.key.shape[0])

    def ahead(self, group: np.ndarray, s_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First entry strictly ahead of ``(group, s)`` (wrapping on closed carriageways).

        Returns ``(row, rear_m)``: row ``E`` and ``rear = inf`` where there is none; ``rear`` is
        shifted by a lap where the search wrapped.
        """
        pos = np.searchsorted(self.key, group * GROUP_KEY + s_m, side="right")
        hit = self.group[pos] == group
        first = np.searchsorted(self.key, group * GROUP_KEY, side="left")
        lap = self.wrap_m[group]
        wrap = ~hit & (self.group[first] == group) & np.isfinite(lap)
        row = np.where(hit, pos, np.where(wrap, first, self.size))
        return row, self.rear_m[row] + np.where(wrap, lap, 0.0)

    def behind(self, group: np.ndarray, s_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Last entry strictly behind ``(group, s)``: ``(row, front_m)`` (``-inf`` if none)."""
        pos = np.searchsorted(self.key, group * GROUP_KEY + s_m, side="left") - 1
        hit = (pos >= 0) & (self.group[pos] == group)
        last = np.searchsorted(self.key, (group + 1) * GROUP_KEY, side="left") - 1
        lap = self.wrap_m[group]
        wrap = ~hit & (last >= 0) & (self.group[last] == group) & np.isfinite(lap)
        row = np.where(hit, pos, np.where(wrap, last, self.size))
        return row, self.front_m[row] - np.where(wrap, lap, 0.0)
