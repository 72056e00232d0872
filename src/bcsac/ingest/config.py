"""Configuration of ``bcsac ingest``."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class IngestConfig:
    """How logs become segments. Loadable from the ``[ingest]`` table of a TOML file."""

    rate_hz: float = 15.0
    """Rate of the segment grid; every log is resampled to it."""
    num_steps: int = 151
    """States per segment (151 at 15 Hz = 10 s, 150 actions)."""
    stride_steps: int = 150
    """Grid steps between starts of consecutive segments (150: back to back, sharing a state)."""
    max_gap_s: float = 0.5
    """Never interpolate across a gap between source samples longer than this (steps invalid)."""
    max_agents: int = 64
    """Agents kept per segment besides the ego, nearest to the ego first."""
    agent_radius_m: float = 100.0
    """Agents never closer to the ego than this during a segment are dropped."""
    map_radius_m: float = 100.0
    """Map polylines are clipped to this distance from the ego path."""
    light_radius_m: float = 100.0
    """Traffic lights farther than this from the ego path are dropped."""
    route_extension_m: float = 60.0
    """How far the route continues along lanes past the ego's last logged position."""
    test_fraction: float = 0.2
    """Share of (vehicle, day) pairs that go to the test split."""
    split_salt: str = "bcsac-split-v1"
    """Salt of the (vehicle, day) hash; change it to draw a different split."""
    shard_target_bytes: int = 8 * 1024 * 1024
    """Inputs are grouped into shards of about this many bytes (the unit of work and of resume)."""
    max_rows_per_file: int = 2048
    """Upper bound on rows per Parquet part file (bounds file size)."""

    @property
    def dt_s(self) -> float:
        """Grid step in seconds."""
        return 1.0 / self.rate_hz

    @property
    def duration_s(self) -> float:
        """Segment length in seconds."""
        return (self.num_steps - 1) * self.dt_s
