"""Inverse dynamics: bcsac's solver against the naive scipy baseline and the closed-form inverse.

Tracks come from bcsac's own bicycle model (``bcsac.inverse_dynamics.synthetic``: smooth random
steer and accel, 15 Hz, 10 s), so the true actions are known. Two noise levels are added to the
logged x, y and heading: 2 cm / 0.005 rad (ego localisation) and 5 cm / 0.01 rad (tracked
objects); the logged velocity is the central difference of the noisy positions. Then, in this one
process, pinned to one core, on the same tracks:

* (a) bcsac  : ``solve_smooth``, the whole-track banded Levenberg-Marquardt fit;
* (b) naive  : ``scipy.optimize.least_squares`` once per step (finite-difference Jacobian, bounds),
               from the logged state to the logged corners of the next step;
* (c) closed : the closed-form inverse (docs/inverse_dynamics.md): accel = dv/dt, curvature from
               dheading.

It also times (d), the same whole-track problem as (a) handed to ``scipy.optimize.least_squares``
one track at a time with ``jac_sparsity`` (finite differences over the block-banded pattern), to
show what the batched band solver buys over a general sparse solver.

For each it prints steps/s (median of ``--reps``), action RMSE against the truth, and the replay
drift against the truth (RMS corner distance of the open-loop replay from the solver's start state,
pooled over all states of all tracks: p50, p95). (b) is slow, so it runs on the first
``--naive-tracks`` tracks, and (a) is timed on those same tracks too for the speed ratio.

Usage:  python benchmarks/inverse_dynamics.py [--tracks 512] [--naive-tracks 16] [--sparse-tracks 1]
                                             [--reps 5]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core: set before numpy loads its BLAS

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402
from scipy.sparse import lil_matrix  # noqa: E402

from bcsac.dynamics import closed_form_inverse, corner_rmse, corners, rollout, step  # noqa: E402
from bcsac.inverse_dynamics.config import InverseDynamicsConfig  # noqa: E402
from bcsac.inverse_dynamics.smooth import (  # noqa: E402
    BLOCK,
    _cost,
    _residuals,
    make_problem,
    solve_smooth,
    warm_start,
)
from bcsac.inverse_dynamics.synthetic import TrueTracks, noisy_tracks, true_tracks  # noqa: E402
from bcsac.inverse_dynamics.tracks import Tracks  # noqa: E402

DT = 1.0 / 15.0
T = 150
NOISE = (("ego localisation", 0.02, 0.005), ("tracked objects", 0.05, 0.01))
CFG = InverseDynamicsConfig()
PARAMS = CFG.bicycle()


def solver_a(tracks: Tracks) -> tuple[np.ndarray, np.ndarray]:
    states, actions, _ = solve_smooth(tracks, CFG, DT)  # CFG.batch_agents tracks per solve
    return states[:, 0], actions


def _corner_residuals(u: np.ndarray, s: np.ndarray, goal: np.ndarray, size: tuple) -> np.ndarray:
    nxt = step(s, u, PARAMS.wheelbase_m(size[0]), DT, PARAMS.rear_fraction)
    return (corners(nxt[0], nxt[1], nxt[2], *size) - goal).ravel() / 2.0


def solver_b(tracks: Tracks) -> tuple[np.ndarray, np.ndarray]:
    """The naive baseline: one scipy call per step (a Python loop, by design)."""
    states, poses = tracks.states(), tracks.poses()
    actions = np.zeros((tracks.num_tracks, T, 2))
    for b in range(tracks.num_tracks):
        size = (tracks.length_m[b], tracks.width_m[b])
        goals = corners(poses[b, :, 0], poses[b, :, 1], poses[b, :, 2], *size)
        for t in range(T):
            fit = least_squares(
                _corner_residuals,
                np.zeros(2),
                args=(states[b, t], goals[t + 1], size),
                bounds=(PARAMS.lower(), PARAMS.upper()),
            )
            actions[b, t] = fit.x
    return states[:, 0], actions


def _whole_track_sparsity(n_k: int) -> lil_matrix:
    """Block pattern of the residuals of ``smooth._residuals`` (in their concatenation order)."""
    one = [(3, 1), (1, 1)]  # corner (3 per step), speed: block t only
    two = [(4, 2), (2, 2)]  # dynamics, rate: blocks t and t+1
    rows: list[tuple[int, int]] = []  # (block, blocks touched) per residual row
    for per, span in one + two + [(2, 1), (2, 1)]:  # + prior, bound
        count = n_k if span == 1 else n_k - 1
        rows += [(k, span) for k in range(count) for _ in range(per)]
    pattern = lil_matrix((len(rows), n_k * BLOCK), dtype=int)
    for i, (k, span) in enumerate(rows):
        pattern[i, k * BLOCK : (k + span) * BLOCK] = 1
    return pattern


def solver_d(tracks: Tracks) -> tuple[np.ndarray, np.ndarray]:
    """(a)'s problem, scipy's sparse trust-region solver, one track per call."""
    n_k = T + 1
    pattern = _whole_track_sparsity(n_k)
    state0, actions = np.zeros((tracks.num_tracks, 4)), np.zeros((tracks.num_tracks, T, 2))
    names = ("corner", "speed", "dynamics", "rate", "prior", "bound")
    for b in range(tracks.num_tracks):
        p = make_problem(tracks.take(np.array([b])), CFG, DT)

        def fun(zf: np.ndarray, p=p) -> np.ndarray:
            r = _residuals(zf.reshape(1, n_k, BLOCK), p, jacobians=False)
            return np.concatenate([r[k].ravel() for k in names])

        z = least_squares(fun, warm_start(p).ravel(), jac_sparsity=pattern, method="trf").x
        z = z.reshape(n_k, BLOCK)
        state0[b], actions[b] = z[0, :4], PARAMS.clip(z[:-1, 4:])
    return state0, actions


def solver_c(tracks: Tracks) -> tuple[np.ndarray, np.ndarray]:
    states = tracks.states()
    wheelbase = PARAMS.wheelbase_m(tracks.length_m)
    return states[:, 0], closed_form_inverse(states, wheelbase, DT, PARAMS)


def whole_track_cost(tracks: Tracks, state0: np.ndarray, actions: np.ndarray) -> float:
    """(a)'s objective at the states replayed from ``state0`` with ``actions`` (summed)."""
    p = make_problem(tracks, CFG, DT)
    states = rollout(state0, actions, p.wheelbase_m, DT, PARAMS.rear_fraction)
    z = np.concatenate([states, np.concatenate([actions, actions[:, -1:]], axis=1)], axis=-1)
    return float(_cost(_residuals(z, p, jacobians=False)).sum())


def timed(
    fn: Callable[[Tracks], tuple[np.ndarray, np.ndarray]], tracks: Tracks, reps: int
) -> tuple[float, tuple[np.ndarray, np.ndarray]]:
    """Median steps/s over ``reps`` runs, and the last result."""
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn(tracks)
        times.append(time.perf_counter() - t0)
    return tracks.num_tracks * T / statistics.median(times), out


def scores(truth: TrueTracks, state0: np.ndarray, actions: np.ndarray) -> dict[str, float]:
    err = actions - truth.actions
    wheelbase = PARAMS.wheelbase_m(truth.length_m)
    replay = rollout(state0, actions, wheelbase, DT, PARAMS.rear_fraction)
    drift = corner_rmse(replay, truth.states, truth.length_m[:, None], truth.width_m[:, None])
    return {
        "steer_rmse": float(np.sqrt((err[..., 0] ** 2).mean())),
        "accel_rmse": float(np.sqrt((err[..., 1] ** 2).mean())),
        "drift_p50": float(np.percentile(drift, 50)),
        "drift_p95": float(np.percentile(drift, 95)),
    }


def subset(truth: TrueTracks, n: int) -> TrueTracks:
    return TrueTracks(truth.states[:n], truth.actions[:n], truth.length_m[:n], truth.width_m[:n])


def run_level(
    truth: TrueTracks, noise: tuple[float, float], n_naive: int, n_sparse: int, reps: int
) -> dict[str, dict[str, float]]:
    pos_m, heading_rad = noise
    tracks = noisy_tracks(truth, pos_m, heading_rad, DT, seed=1)
    small = tracks.take(np.arange(n_naive))
    small_truth = subset(truth, n_naive)
    tiny = tracks.take(np.arange(n_sparse))
    rows: dict[str, dict[str, float]] = {}
    for name, fn, data, ref, r in (
        ("(a) bcsac", solver_a, tracks, truth, reps),
        ("(a) bcsac, naive's tracks", solver_a, small, small_truth, reps),
        ("(b) naive scipy", solver_b, small, small_truth, 1),
        ("(a) bcsac, (d)'s tracks", solver_a, tiny, subset(truth, n_sparse), reps),
        ("(d) scipy sparse whole-track", solver_d, tiny, subset(truth, n_sparse), 1),
        ("(c) closed form", solver_c, tracks, truth, reps),
    ):
        rate, (state0, actions) = timed(fn, data, r)
        rows[name] = {
            "tracks": data.num_tracks,
            "steps_per_s": rate,
            **scores(ref, state0, actions),
        }
        if data is tiny:
            rows[name]["cost"] = whole_track_cost(tiny, state0, actions)
    return rows


def print_level(label: str, rows: dict[str, dict[str, float]]) -> None:
    head = f"{'solver':28s} {'tracks':>6s} {'steps/s':>11s} {'steer rmse':>10s} "
    print(head + f"{'accel rmse':>10s} {'drift p50':>9s} {'drift p95':>9s}")
    for name, r in rows.items():
        print(
            f"{name:28s} {r['tracks']:6.0f} {r['steps_per_s']:11,.0f} {r['steer_rmse']:10.4f} "
            f"{r['accel_rmse']:10.3f} {r['drift_p50']:9.3f} {r['drift_p95']:9.3f}"
        )
    ratio = (
        rows["(a) bcsac, naive's tracks"]["steps_per_s"] / rows["(b) naive scipy"]["steps_per_s"]
    )
    cost_a, cost_d = rows["(a) bcsac, (d)'s tracks"]["cost"], rows["(d) scipy sparse whole-track"]
    print(f"whole-track cost on (d)'s tracks: (a) {cost_a:.2f}, (d) {cost_d['cost']:.2f}")
    n_naive = rows["(b) naive scipy"]["tracks"]
    print(f"speed ratio (a)/(b) on the same {n_naive:.0f} tracks: {ratio:,.0f}x")


def check_targets(rows: dict[str, dict[str, float]]) -> list[tuple[str, bool]]:
    a, b, c = rows["(a) bcsac"], rows["(b) naive scipy"], rows["(c) closed form"]
    a_small = rows["(a) bcsac, naive's tracks"]
    better = all(
        a[k] < b[k] and a[k] < c[k] for k in ("steer_rmse", "accel_rmse", "drift_p50", "drift_p95")
    )
    return [
        ("(a) >= 100x (b) steps/s", a_small["steps_per_s"] >= 100 * b["steps_per_s"]),
        ("(a) >= 100k steps/s on one core", a["steps_per_s"] >= 100_000),
        ("replay drift p95 <= 0.10 m", a["drift_p95"] <= 0.10),
        ("steer RMSE <= 0.03 rad", a["steer_rmse"] <= 0.03),
        ("accel RMSE <= 0.5 m/s^2", a["accel_rmse"] <= 0.5),
        ("every accuracy figure of (a) better than (b) and (c)", better),
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tracks", type=int, default=512)
    ap.add_argument("--naive-tracks", type=int, default=16)
    ap.add_argument("--sparse-tracks", type=int, default=1, help="tracks for (d): ~40 s each")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    truth = true_tracks(args.tracks, T, DT, seed=args.seed)
    print(f"{args.tracks} tracks x {T} steps at 15 Hz from the bicycle model, seed {args.seed}")
    results = {}
    for label, pos_m, heading_rad in NOISE:
        print(f"\n== {label}: {pos_m * 100:g} cm position, {heading_rad:g} rad heading noise ==")
        results[label] = run_level(
            truth, (pos_m, heading_rad), args.naive_tracks, args.sparse_tracks, args.reps
        )
        print_level(label, results[label])
    print("\ntargets at 5 cm noise:")
    for name, ok in check_targets(results["tracked objects"]):
        print(f"  {'PASS' if ok else 'FAIL'}  {name}")


if __name__ == "__main__":
    main()
