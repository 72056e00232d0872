"""Reference curves made of straight and circular pieces, evaluated vectorised.

A point of a carriageway is given by ``(curve, s, d)``: arc length ``s`` along the curve and lateral
offset ``d`` to the **right** of it. Closed curves wrap ``s`` modulo their length.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Piece", "CurveSet", "chain", "reverse_chain", "round_rect_sdf"]

_KEY = 1.0e5
"""Stride of the combined (curve, s) search key; longer than any curve."""

Piece = tuple[float, float]
"""(length_m, curvature_1pm) of one piece; curvature > 0 turns left."""


def chain(
    start_xy: tuple[float, float], start_heading_rad: float, pieces: list[Piece]
) -> np.ndarray:
    """Start states of a chain of pieces: (P, 5) rows ``[length, curvature, x0, y0, heading0]``."""
    rows = []
    x, y, h = start_xy[0], start_xy[1], start_heading_rad
    for length, kappa in pieces:
        rows.append((length, kappa, x, y, h))
        half = 0.5 * kappa * length
        x += length * np.cos(h + half) * np.sinc(half / np.pi)
        y += length * np.sin(h + half) * np.sinc(half / np.pi)
        h += kappa * length
    return np.asarray(rows, dtype=np.float64)


def reverse_chain(rows: np.ndarray) -> np.ndarray:
    """The same chain traversed backwards, as :func:`chain` rows."""
    ends = _piece_end(rows)
    rev = []
    for (length, kappa, *_), (xe, ye, he) in zip(rows[::-1], ends[::-1], strict=True):
        rev.append((length, -kappa, xe, ye, he + np.pi))
    return np.asarray(rev, dtype=np.float64)


def _piece_end(rows: np.ndarray) -> np.ndarray:
    """(P, 3) end ``[x, y, heading]`` of each chain row."""
    length, kappa, x0, y0, h0 = rows.T
    half = 0.5 * kappa * length
    sinc = np.sinc(half / np.pi)
    return np.stack(
        [
            x0 + length * np.cos(h0 + half) * sinc,
            y0 + length * np.sin(h0 + half) * sinc,
            h0 + kappa * length,
        ],
        axis=1,
    )


@dataclass(frozen=True)
class CurveSet:
    """Several piecewise line/arc curves in one table, so mixed (curve, s) queries vectorise.

    ``P`` pieces over ``C`` curves; piece ``p`` belongs to curve ``piece_curve[p]``.
    """

    piece_curve: np.ndarray
    """(P,) int64: curve of each piece."""
    piece_s0_m: np.ndarray
    """(P,) float64: arc length at the piece start, within its curve."""
    piece_rows: np.ndarray
    """(P, 5) float64: ``[length, curvature, x0, y0, heading0]`` (see :func:`chain`)."""
    length_m: np.ndarray
    """(C,) float64: length of each curve."""
    closed: np.ndarray
    """(C,) bool: closed curves wrap ``s``."""
    wrap_m: np.ndarray
    """(C,) float64: length for closed curves, ``inf`` for open ones (``np.mod`` divisor)."""
    piece_key: np.ndarray
    """(P,) float64: sorted ``curve * KEY + s0`` for ``searchsorted``."""
    piece_next: np.ndarray
    """(P,) int64: the piece after each one (wrapping on closed curves; itself at an open end)."""
    piece_prev: np.ndarray
    """(P,) int64: the piece before each one (likewise)."""

    @staticmethod
    def build(chains: list[np.ndarray], closed: list[bool]) -> CurveSet:
        """Stack chains (from :func:`chain`) into one set; curve ``i`` is ``chains[i]``."""
        curve, s0 = [], []
        for i, rows in enumerate(chains):
            curve.append(np.full(len(rows), i))
            s0.append(np.concatenate([[0.0], np.cumsum(rows[:-1, 0])]))
        length = np.array([rows[:, 0].sum() for rows in chains])
        closed_a = np.asarray(closed, dtype=bool)
        piece_curve = np.concatenate(curve)
        piece_s0 = np.concatenate(s0)
        return CurveSet(
            piece_curve=piece_curve,
            piece_s0_m=piece_s0,
            piece_rows=np.concatenate(chains),
            length_m=length,
            closed=closed_a,
            wrap_m=np.where(closed_a, length, np.inf),
            piece_key=piece_curve * _KEY + piece_s0,
            **_neighbour_pieces([len(r) for r in chains], closed),
        )

    def wrap(self, curve: np.ndarray, s_m: np.ndarray) -> np.ndarray:
        """``s`` modulo the length on closed curves, unchanged on open ones."""
        return np.mod(s_m, self.wrap_m[curve])

    def frame(self, curve: np.ndarray, s_m: np.ndarray) -> tuple[np.ndarray, ...]:
        """Point, heading and curvature at ``(curve, s)``; any equal shapes.

        Returns ``(x_m, y_m, heading_rad, curvature_1pm)``; headings are continuous along a curve
        except where a closed curve wraps (a jump of 2 pi there). ``s`` outside an open curve
        extrapolates its end pieces.
        """
        curve = np.asarray(curve)
        s = self.wrap(curve, np.asarray(s_m, dtype=np.float64))
        p = np.searchsorted(self.piece_key, curve * _KEY + s, side="right") - 1
        p = np.clip(p, 0, len(self.piece_key) - 1)
        rows = self.piece_rows[p]
        u = s - self.piece_s0_m[p]
        kappa, h0 = rows[..., 1], rows[..., 4]
        half = 0.5 * kappa * u
        sinc = np.sinc(half / np.pi)
        x = rows[..., 2] + u * np.cos(h0 + half) * sinc
        y = rows[..., 3] + u * np.sin(h0 + half) * sinc
        return x, y, h0 + kappa * u, kappa

    def piece_of(self, curve: np.ndarray, s_mod: np.ndarray) -> np.ndarray:
        """Piece index at already wrapped arc lengths."""
        p = np.searchsorted(self.piece_key, curve * _KEY + s_mod, side="right") - 1
        return np.maximum(p, 0)

    def curvature(self, curve: np.ndarray, s_mod: np.ndarray) -> np.ndarray:
        """Curvature at already wrapped arc lengths (cheap: no trigonometry)."""
        return self.piece_rows[self.piece_of(curve, s_mod), 1]

    def advance(
        self,
        piece: np.ndarray,
        s_m: np.ndarray,
        s_mod: np.ndarray,
        d_m: np.ndarray,
        path_m: np.ndarray,
    ) -> np.ndarray:
        """Arc length reached after moving ``path_m`` (signed) along the offset curve at ``d``,
        from ``s`` (wrapped: ``s_mod``, in piece ``piece``).

        Exact across one change of curvature (steps are much shorter than pieces), so moving at a
        steady path speed stays steady where a straight meets an arc.
        """
        fwd = path_m >= 0
        dist = np.abs(path_m)
        start = self.piece_s0_m[piece]
        room = np.where(fwd, start + self.piece_rows[piece, 0] - s_mod, s_mod - start)
        stretch0 = 1.0 + self.piece_rows[piece, 1] * d_m
        step = dist / stretch0
        nxt = np.where(fwd, self.piece_next[piece], self.piece_prev[piece])
        crossed = room + (dist - room * stretch0) / (1.0 + self.piece_rows[nxt, 1] * d_m)
        return s_m + np.where(fwd, 1.0, -1.0) * np.where(step > room, crossed, step)

    def place(
        self, curve: np.ndarray, s_m: np.ndarray, d_m: np.ndarray | float
    ) -> tuple[np.ndarray, np.ndarray]:
        """World position of ``(curve, s, d)``, ``d`` to the right of the curve."""
        x, y, h, _ = self.frame(curve, s_m)
        return x + d_m * np.sin(h), y - d_m * np.cos(h)

    def project(self, curve: int, xy: tuple[float, float], step_m: float = 0.05) -> float:
        """Arc length of the point of ``curve`` nearest to ``xy`` (dense search: world building)."""
        s = np.arange(0.0, self.length_m[curve], step_m)
        x, y, _, _ = self.frame(np.full(s.shape, curve), s)
        return float(s[np.argmin((x - xy[0]) ** 2 + (y - xy[1]) ** 2)])


def _neighbour_pieces(counts: list[int], closed: list[bool]) -> dict[str, np.ndarray]:
    nxt, prv, first = [], [], 0
    for n, ring in zip(counts, closed, strict=True):
        idx = np.arange(first, first + n)
        nxt.append(np.where(idx + 1 < first + n, idx + 1, first if ring else idx))
        prv.append(np.where(idx - 1 >= first, idx - 1, first + n - 1 if ring else idx))
        first += n
    return dict(
        piece_next=np.concatenate(nxt).astype(np.int64),
        piece_prev=np.concatenate(prv).astype(np.int64),
    )


def round_rect_sdf(xy: np.ndarray, half_x_m: float, half_y_m: float, radius_m: float) -> np.ndarray:
    """(n,) signed distance of (n, 2) points to a rounded rectangle centred at the origin."""
    q = np.abs(xy) - np.array([half_x_m - radius_m, half_y_m - radius_m])
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    return outside + np.minimum(np.max(q, axis=-1), 0.0) - radius_m
