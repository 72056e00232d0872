"""The generator's API: ids, calendar, determinism, rate independence, noise streams."""

from __future__ import annotations

import dataclasses
import datetime as dt
from pathlib import Path

import numpy as np
import pytest

from bcsac.config import field_docs, replace_from
from bcsac.schema import AgentType, RawLog
from bcsac.synth import SynthConfig, generate, generate_log, generate_log_with_events

from .conftest import CLEAN

SHORT = dataclasses.replace(CLEAN, minutes=0.5)


def _arrays(log: RawLog) -> dict[str, np.ndarray]:
    out = {}
    for part in ("tracks", "map", "lights"):
        obj = getattr(log, part)
        for name in obj.__dataclass_fields__:
            out[f"{part}.{name}"] = getattr(obj, name)
    return out


def _by_key(log: RawLog) -> dict[tuple[str, int], int]:
    tr = log.tracks
    pairs = zip(tr.track_index, tr.time_ns, strict=True)
    return {(str(tr.track_id[k]), int(t)): i for i, (k, t) in enumerate(pairs)}


def test_every_config_field_is_documented() -> None:
    docs = field_docs(SynthConfig)
    missing = [f.name for f in dataclasses.fields(SynthConfig) if not docs.get(f.name)]
    assert not missing
    assert replace_from(SynthConfig(), ["minutes=2", "seed=3"]) == SynthConfig(minutes=2.0, seed=3)


def test_ids_calendar_and_ego() -> None:
    cfg = dataclasses.replace(SHORT, seed=7, num_vehicles=3, num_days=4)
    logs = [generate_log(cfg, i) for i in (0, 4)]
    assert [log.log_id for log in logs] == ["synth-s7-0000", "synth-s7-0004"]
    assert [log.vehicle_id for log in logs] == ["veh-00", "veh-01"]
    assert [log.day for log in logs] == ["2026-03-02", "2026-03-03"]
    for log in logs:
        tr = log.tracks
        midnight = dt.datetime.fromisoformat(log.day).replace(tzinfo=dt.timezone.utc)
        day_ns = int(midnight.timestamp()) * 10**9
        assert day_ns <= tr.time_ns.min() and tr.time_ns.max() < day_ns + 86400 * 10**9
        assert tr.is_ego.sum() == 1 and tr.track_id[tr.is_ego][0] == "ego"
        ego_times = tr.time_ns[tr.track_index == np.flatnonzero(tr.is_ego)[0]]
        assert np.array_equal(ego_times, np.unique(tr.time_ns))  # valid for the whole log
        assert len(ego_times) == int(cfg.minutes * 60 * cfg.rate_hz)
        assert len(set(tr.track_id.tolist())) == tr.n_tracks
        assert np.isfinite(tr.vx_mps).all() and np.isfinite(tr.vy_mps).all()


def test_generate_yields_num_logs() -> None:
    cfg = dataclasses.replace(SHORT, minutes=0.1, num_logs=2)
    assert [log.log_id for log in generate(cfg)] == ["synth-s0-0000", "synth-s0-0001"]


def test_deterministic_and_index_dependent() -> None:
    cfg = SynthConfig(minutes=0.5, hazard_rate_per_min=3.0, time_jitter_s=0.01)
    (a, ev_a), (b, ev_b) = generate_log_with_events(cfg, 1), generate_log_with_events(cfg, 1)
    arrays_a, arrays_b = _arrays(a), _arrays(b)
    for name, arr in arrays_a.items():
        assert arr.dtype == arrays_b[name].dtype and np.array_equal(arr, arrays_b[name]), name
    assert ev_a == ev_b
    other = generate_log(cfg, 2).tracks
    assert other.n_obs != a.tracks.n_obs or not np.array_equal(other.x_m, a.tracks.x_m)


def test_rate_independent_motion() -> None:
    slow = generate_log(SHORT, 0)
    fast = generate_log(dataclasses.replace(SHORT, rate_hz=20.0), 0)
    assert fast.tracks.n_obs > 1.8 * slow.tracks.n_obs
    ks, kf = _by_key(slow), _by_key(fast)
    common = sorted(set(ks) & set(kf))
    assert len(common) == len(ks)  # every 10 Hz observation is also a 20 Hz one
    i, j = np.array([ks[k] for k in common]), np.array([kf[k] for k in common])
    a, b = slow.tracks, fast.tracks
    assert np.hypot(a.x_m[i] - b.x_m[j], a.y_m[i] - b.y_m[j]).max() < 1e-3
    assert np.abs(a.heading_rad[i] - b.heading_rad[j]).max() < 1e-6
    assert np.abs(a.vx_mps[i] - b.vx_mps[j]).max() < 1e-3


def test_noise_has_its_own_stream() -> None:
    clean = generate_log(SHORT, 0)
    noisy_cfg = dataclasses.replace(SHORT, position_noise_m=0.05, heading_noise_rad=0.01)
    noisy = generate_log(noisy_cfg, 0)
    assert np.array_equal(clean.tracks.track_id, noisy.tracks.track_id)
    assert np.array_equal(clean.tracks.time_ns, noisy.tracks.time_ns)
    err = noisy.tracks.x_m - clean.tracks.x_m
    assert 0.04 < err.std() < 0.06 and abs(err.mean()) < 0.005
    assert 0.008 < (noisy.tracks.heading_rad - clean.tracks.heading_rad).std() < 0.012


def test_time_jitter_keeps_times_increasing() -> None:
    cfg = dataclasses.replace(SHORT, minutes=0.2, rate_hz=15.0, time_jitter_s=0.02)
    tr = generate_log(cfg, 0).tracks
    ego = np.flatnonzero(tr.track_index == np.flatnonzero(tr.is_ego)[0])
    t = (tr.time_ns[ego] - tr.time_ns[ego[0]]) / 1e9
    assert (np.diff(t) > 0).all()
    grid = np.arange(len(t)) / cfg.rate_hz
    assert 0 < np.abs(t - grid).max() <= 0.4 / cfg.rate_hz + 1e-6
    for k in range(tr.n_tracks):
        assert (np.diff(tr.time_ns[tr.track_index == k]) > 0).all()


def test_motion_is_consistent(clean_logs: list) -> None:
    """Reported velocities match finite differences; headings follow the motion; box sizes."""
    tr = clean_logs[0][0].tracks
    for k in range(tr.n_tracks):
        obs = np.flatnonzero(tr.track_index == k)
        if len(obs) < 3:
            continue
        t = tr.time_ns[obs] / 1e9
        vx_fd = np.diff(tr.x_m[obs]) / np.diff(t)
        vx_mid = 0.5 * (tr.vx_mps[obs][1:] + tr.vx_mps[obs][:-1])
        tol = 0.3 if tr.track_type[k] == AgentType.PEDESTRIAN else 0.05
        assert np.abs(vx_fd - vx_mid).max() < tol, tr.track_id[k]
        assert np.abs(np.diff(tr.heading_rad[obs])).max() < 0.5, tr.track_id[k]
        speed = np.hypot(tr.vx_mps[obs], tr.vy_mps[obs])
        moving = speed > 1.0
        if tr.track_type[k] != AgentType.PEDESTRIAN and moving.any():
            dh = np.arctan2(tr.vy_mps[obs], tr.vx_mps[obs]) - tr.heading_rad[obs]
            assert np.abs(np.mod(dh[moving] + np.pi, 2 * np.pi) - np.pi).max() < 0.05
    kinds = tr.track_type
    veh = kinds == AgentType.VEHICLE
    assert ((tr.length_m[veh] >= 4.0) & (tr.length_m[veh] <= 5.2)).all()
    assert ((tr.width_m[veh] >= 1.8) & (tr.width_m[veh] <= 2.1)).all()
    assert np.allclose(tr.length_m[kinds == AgentType.PEDESTRIAN], 0.6)
    assert np.abs(tr.length_m[kinds == AgentType.CYCLIST] - 1.8).max() < 0.15
    assert not tr.size_default.any()


@pytest.mark.parametrize("cross_roads", [0, 1])
def test_other_layouts_generate(cross_roads: int) -> None:
    log = generate_log(
        dataclasses.replace(SHORT, minutes=0.2, cross_roads=cross_roads, lanes_per_direction=3), 0
    )
    assert log.tracks.is_ego.sum() == 1
    assert (len(log.lights.light_id) > 0) == (cross_roads > 0)


def test_worker_processes_write_the_same_corpus(tmp_path: Path) -> None:
    from bcsac.synth.corpus import write_corpus

    cfg = SynthConfig(seed=4, num_logs=2, minutes=0.1)
    one = write_corpus(tmp_path / "one", cfg, "mcap")
    two = write_corpus(tmp_path / "two", cfg, "mcap", workers=2)
    assert [p.relative_to(tmp_path / "one") for p in one] == [
        p.relative_to(tmp_path / "two") for p in two
    ]
    assert all(a.read_bytes() == b.read_bytes() for a, b in zip(one, two, strict=True))
