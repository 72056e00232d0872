"""Inverse dynamics: bcsac's solver against the naive scipy baseline and the closed-form inverse.

Tracks come from bcsac's own bicycle model (``bcsac.inverse_dynamics.synthetic``: smooth random
steer and accel, 15 Hz, 10 s), so the true actions are known. Two noise levels are added to the
logged x, y and heading: 2 cm / 0.005 rad (ego localisation) and 5 cm / 0.01 rad (tracked
objects); the logged velocity is the central difference of the noisy positions. Then, in this one
process, pinned to one core, on the same tracks:

* (a) bcsac  : ``solve_smooth``, the whole-track banded Levenberg-Marquardt fit;
* (b) naive  : ``scipy.optimize.least_squares`` once per step (finite-difference Jacobian, bounds),
               from the logged state to the logged corners of the next step;
* (c) closed : the closed-form inverse of SPEC section 4 (accel = dv/dt, curvature from dheading).

For each it prints steps/s (median of ``--reps``), action RMSE against the truth, and the replay
drift against the truth (RMS corner distance of the open-loop replay from the solver's start state,
pooled over all states of all tracks: p50, p95). (b) is slow, so it runs on the first
``--naive-tracks`` tracks, and (a) is timed on those same tracks too for the speed ratio.

Usage:  python benchmarks/inverse_dynamics.py [--tracks 512] [--naive-tracks 16] [--reps 5]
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

from bcsac.dynamics import closed_form_inverse, corner_rmse, corners, rollout, step  # noqa: E402
from bcsac.inverse_dynamics.config import InverseDynamicsConfig  # noqa: E402
from bcsac.inverse_dynamics.smooth import solve_smooth  # noqa: E402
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


def solver_c(tracks: Tracks) -> tuple[np.ndarray, np.ndarray]:
    states = tracks.states()
    wheelbase = PARAMS.wheelbase_m(tracks.length_m)
    return states[:, 0], closed_form_inverse(states, wheelbase, DT, PARAMS)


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
    truth: TrueTracks, pos_m: float, heading_rad: float, n_naive: int, reps: int, seed: int
) -> dict[str, dict[str, float]]:
    tracks = noisy_tracks(truth, pos_m, heading_rad, DT, seed)
    small = tracks.take(np.arange(n_naive))
    small_truth = subset(truth, n_naive)
    rows: dict[str, dict[str, float]] = {}
    for name, fn, data, ref, r in (
        ("(a) bcsac", solver_a, tracks, truth, reps),
        ("(a) bcsac, naive's tracks", solver_a, small, small_truth, reps),
        ("(b) naive scipy", solver_b, small, small_truth, 1),
        ("(c) closed form", solver_c, tracks, truth, reps),
    ):
        rate, (state0, actions) = timed(fn, data, r)
        rows[name] = {
            "tracks": data.num_tracks,
            "steps_per_s": rate,
            **scores(ref, state0, actions),
        }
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
        results[label] = run_level(truth, pos_m, heading_rad, args.naive_tracks, args.reps, 1)
        print_level(label, results[label])
    print("\ntargets at 5 cm noise:")
    for name, ok in check_targets(results["tracked objects"]):
        print(f"  {'PASS' if ok else 'FAIL'}  {name}")


if __name__ == "__main__":
    main()
