"""What the fit consumes: logged poses of B tracks on one grid, gaps filled for a warm start."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bcsac.dynamics import signed_speed


@dataclass(frozen=True)
class Tracks:
    """B tracks of K = T + 1 states each. Invalid steps hold the nearest valid value (so arrays are
    finite everywhere) and carry no weight in the fit."""

    x_m: np.ndarray
    """(B, K) float64 box-centre x."""
    y_m: np.ndarray
    """(B, K) float64 box-centre y."""
    heading_rad: np.ndarray
    """(B, K) float64, unwrapped along time (continuous across +-pi)."""
    speed_mps: np.ndarray
    """(B, K) float64 logged velocity projected on the heading (negative when reversing)."""
    valid: np.ndarray
    """(B, K) bool."""
    length_m: np.ndarray
    """(B,) float64 box length."""
    width_m: np.ndarray
    """(B,) float64 box width."""

    @property
    def num_tracks(self) -> int:
        return int(self.x_m.shape[0])

    @property
    def num_steps(self) -> int:
        """T, the number of actions per track."""
        return int(self.x_m.shape[1]) - 1

    def take(self, index: np.ndarray) -> Tracks:
        """The tracks ``index`` (M,) (integer or boolean index)."""
        return Tracks(**{f: getattr(self, f)[index] for f in self.__dataclass_fields__})

    def poses(self) -> np.ndarray:
        """(B, K, 3) x, y, heading."""
        return np.stack([self.x_m, self.y_m, self.heading_rad], axis=-1)

    def states(self) -> np.ndarray:
        """(B, K, 4) x, y, heading, speed: the logged states."""
        return np.stack([self.x_m, self.y_m, self.heading_rad, self.speed_mps], axis=-1)


def nearest_valid_index(valid: np.ndarray) -> np.ndarray:
    """(B, K) bool -> (B, K) int: index of the last valid step at or before each step, or of the
    first valid step where none precedes it. Rows without any valid step map to 0."""
    n_k = valid.shape[1]
    idx = np.where(valid, np.arange(n_k), -1)
    prev = np.maximum.accumulate(idx, axis=1)
    first = np.where(valid.any(axis=1), valid.argmax(axis=1), 0)
    return np.where(prev >= 0, prev, first[:, None])


def make_tracks(
    x_m: np.ndarray,
    y_m: np.ndarray,
    heading_rad: np.ndarray,
    vx_mps: np.ndarray,
    vy_mps: np.ndarray,
    valid: np.ndarray,
    length_m: np.ndarray,
    width_m: np.ndarray,
) -> Tracks:
    """Tracks from logged (B, K) arrays and (B,) box sizes: fill gaps, unwrap headings."""
    valid = np.asarray(valid, dtype=bool)
    src = nearest_valid_index(valid)
    rows = np.arange(valid.shape[0])[:, None]

    def fill(a: np.ndarray) -> np.ndarray:
        return np.asarray(a, dtype=np.float64)[rows, src]

    heading = np.unwrap(fill(heading_rad), axis=1)
    speed = signed_speed(fill(vx_mps), fill(vy_mps), heading)
    return Tracks(
        x_m=fill(x_m),
        y_m=fill(y_m),
        heading_rad=heading,
        speed_mps=speed,
        valid=valid,
        length_m=np.asarray(length_m, dtype=np.float64),
        width_m=np.asarray(width_m, dtype=np.float64),
    )
