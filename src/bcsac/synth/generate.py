"""Public entry points: one :class:`RawLog` per ``(config, index)``, deterministically."""

from __future__ import annotations

import datetime as dt
import functools
import logging
from collections.abc import Iterator

import numpy as np

from bcsac.schema import RawLog
from bcsac.synth.config import HazardEvent, SynthConfig
from bcsac.synth.hazards import HazardLog, plan_hazards
from bcsac.synth.lights import plan_signals
from bcsac.synth.populate import Densities
from bcsac.synth.render import Noise, TrackIndex, render_tracks
from bcsac.synth.roadmap import MapBuild, build_lights, build_map
from bcsac.synth.sim import Recording, Streams, simulate
from bcsac.synth.world import Layout, _build_world, build_world

__all__ = ["generate", "generate_log", "generate_log_with_events", "output_times", "log_start_ns"]

logger = logging.getLogger(__name__)

SOURCE_FORMAT = "bcsac-synth"
_STREAMS = ("signals", "traffic", "ego", "hazard_plan", "hazards", "noise", "jitter")


def _rng(cfg: SynthConfig, index: int, stream: str) -> np.random.Generator:
    """Independent stream ``stream`` of log ``index`` (changing one never shifts another)."""
    seq = np.random.SeedSequence(entropy=cfg.seed, spawn_key=(index, _STREAMS.index(stream)))
    return np.random.default_rng(seq)


def output_times(cfg: SynthConfig, index: int) -> np.ndarray:
    """(K,) log seconds of the output frames: ``k / rate_hz`` plus clipped jitter."""
    duration = cfg.minutes * 60.0
    n = int(round(duration * cfg.rate_hz))
    t = np.arange(n) / cfg.rate_hz
    if cfg.time_jitter_s > 0:
        limit = 0.4 / cfg.rate_hz
        jitter = _rng(cfg, index, "jitter").normal(0.0, cfg.time_jitter_s, n)
        t = np.clip(t + np.clip(jitter, -limit, limit), 0.0, duration)
    return t


def log_start_ns(cfg: SynthConfig, index: int) -> tuple[str, str, int]:
    """``(vehicle_id, day, t0_ns)``: logs cycle over vehicles, then days, then slots of a day."""
    vehicle = index % cfg.num_vehicles
    day_index = (index // cfg.num_vehicles) % cfg.num_days
    slot_len_s = cfg.minutes * 60.0 + 300.0
    slots_per_day = max(1, int(14 * 3600 // slot_len_s))
    slot = (index // (cfg.num_vehicles * cfg.num_days)) % slots_per_day
    day = dt.date.fromisoformat(cfg.first_day) + dt.timedelta(days=day_index)
    midnight = dt.datetime(day.year, day.month, day.day, tzinfo=dt.timezone.utc)
    start_s = 7 * 3600 + slot * slot_len_s + 23.0 * (index % 11)  # < the 300 s between slots
    t0_ns = int(midnight.timestamp()) * 1_000_000_000 + int(round(start_s * 1e9))
    return f"veh-{vehicle:02d}", day.isoformat(), t0_ns


@functools.lru_cache(maxsize=8)
def _map_for(layout: Layout, step_m: float) -> MapBuild:
    return build_map(_build_world(layout), step_m)


def _events(
    rec: Recording, tix: TrackIndex, used: np.ndarray, track_ids: np.ndarray, t0_ns: int
) -> list[HazardEvent]:
    """Hazards with the id of the actor's track at onset (nearest visible run otherwise)."""
    out = []
    for kind, onset_s, uid, severity in rec.hazards:
        mine = np.flatnonzero(tix.uid[used] == uid)
        if len(mine):
            first, last = tix.first_s[used[mine]], tix.last_s[used[mine]]
            miss = np.maximum(first - onset_s, 0) + np.maximum(onset_s - last, 0)
            track_id = str(track_ids[mine[int(np.argmin(miss))]])
        else:
            track_id = f"{'ped' if kind == 'ped_step_out' else 'veh'}-{uid:05d}"
        out.append(
            HazardEvent(
                kind=kind,
                time_ns=t0_ns + int(round(onset_s * 1e9)),
                track_id=track_id,
                severity=float(severity),
            )
        )
    return out


def generate_log_with_events(cfg: SynthConfig, index: int) -> tuple[RawLog, list[HazardEvent]]:
    """Log ``index`` of ``cfg`` and the designed hazards that happened in it."""
    world = build_world(cfg)
    duration = cfg.minutes * 60.0
    plan = plan_signals(len(world.inter_xy), _rng(cfg, index, "signals"))
    hazards = HazardLog(
        pending=plan_hazards(
            cfg.hazard_rate_per_min, duration, _rng(cfg, index, "hazard_plan"), cfg.hazard_kinds
        )
    )
    streams = Streams(
        traffic=_rng(cfg, index, "traffic"),
        ego=_rng(cfg, index, "ego"),
        hazards=_rng(cfg, index, "hazards"),
    )
    rec = simulate(
        world,
        plan,
        Densities(factor=cfg.traffic_density),
        hazards,
        streams,
        duration,
        cfg.warmup_s,
        cfg.internal_rate_hz,
    )
    vehicle_id, day, t0_ns = log_start_ns(cfg, index)
    t_s = output_times(cfg, index)
    noise = Noise(
        cfg.position_noise_m,
        cfg.heading_noise_rad,
        cfg.velocity_noise_mps,
        _rng(cfg, index, "noise"),
    )
    tracks, tix, used = render_tracks(world, rec, t_s, t0_ns, cfg.sensor_range_m, noise)
    mapb = _map_for(world.layout, cfg.map_resolution_m)
    t_ns = t0_ns + np.round(t_s * 1e9).astype(np.int64)
    lights = build_lights(world, plan, mapb.incoming_lane_id, t_s, t_ns)
    log = RawLog(
        log_id=f"synth-s{cfg.seed}-{index:04d}",
        vehicle_id=vehicle_id,
        day=day,
        tracks=tracks,
        map=mapb.raw,
        lights=lights,
        source_format=SOURCE_FORMAT,
    )
    events = _events(rec, tix, used, tracks.track_id, t0_ns)
    logger.debug(
        "log %s: %d tracks, %d observations, %d hazards",
        log.log_id,
        tracks.n_tracks,
        tracks.n_obs,
        len(events),
    )
    return log, events


def generate_log(cfg: SynthConfig, index: int) -> RawLog:
    """Log ``index`` of ``cfg`` (deterministic in both)."""
    return generate_log_with_events(cfg, index)[0]


def generate(cfg: SynthConfig) -> Iterator[RawLog]:
    """Logs ``0 .. num_logs - 1`` of ``cfg``."""
    for index in range(cfg.num_logs):
        yield generate_log(cfg, index)
