"""Engines of the rollout workers: the same worker body in the learner's process, in worker
processes on this machine (``engine="local"``) or as Ray actors (``engine="ray"``).

A :class:`WorkerSpec` says what one worker drives (dataset, segments, envs, seed, configs); a
:class:`RolloutActor` is the worker body, identical for every engine: a
:class:`~bcsac.training.collect.RolloutWorker` on the CPU plus a local
:class:`~bcsac.training.networks.Actor` that loads the learner's weights every round and samples
its (stochastic) actions with the worker's own seeded generator.

A :class:`WorkerPool` runs one *round* on every worker: ``dispatch(policy_state, num_steps)``
starts it and returns at once (processes and Ray actors simulate while the learner trains),
``collect()`` waits for it and gives ``(Transitions, EpisodeStats)`` per worker, in worker order.
For the same specs and the same calls, :class:`InlinePool`, :class:`ProcessPool` and
:class:`RayPool` return bitwise identical transitions: each worker owns its generators and runs
torch with one CPU thread, so nothing depends on timing or on where it runs.

A worker's exception is raised in the learner as :class:`RolloutWorkerError` with the worker's
traceback text; a worker process or actor that died raises it too, instead of hanging.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import pickle
import signal
import time
import traceback
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from types import TracebackType
from typing import Any, Protocol, TypeVar, runtime_checkable

import torch

from bcsac.device import cpu_threads
from bcsac.runner import check_engine, start_ray
from bcsac.sim.config import ObservationConfig, RewardConfig, SimConfig
from bcsac.sim.observations import Observation
from bcsac.training.collect import EpisodeStats, RolloutWorker
from bcsac.training.config import NetworkConfig
from bcsac.training.networks import Actor
from bcsac.training.transitions import Transitions

__all__ = [
    "InlinePool",
    "PolicyState",
    "ProcessPool",
    "RayPool",
    "RolloutActor",
    "RolloutWorkerError",
    "RoundResult",
    "WorkerPool",
    "WorkerSpec",
    "cpu_state",
    "make_pool",
]

log = logging.getLogger(__name__)

PolicyState = Mapping[str, torch.Tensor]
"""The actor's ``state_dict`` (any device; the pools send a CPU copy)."""
RoundResult = tuple[Transitions, EpisodeStats]
"""One worker's round: num_steps * num_envs transitions (step-major) and the episodes finished."""
_SAMPLING_SALT = 0x5DEECE66D
"""Mixed into the spec's seed for the action-sampling generator (the segment draws use the seed
itself), so that the two streams differ."""


class RolloutWorkerError(RuntimeError):
    """A rollout worker raised (the message holds its traceback) or died."""


@dataclass(frozen=True, kw_only=True)
class WorkerSpec:
    """What one rollout worker drives; picklable (it travels to worker processes and actors)."""

    ds: str
    """The dataset folder."""
    split: str = "train"
    """Its split whose segments are driven."""
    segment_ids: tuple[str, ...]
    """The segments (episodes draw ``num_envs`` of them; at least one)."""
    num_envs: int = 16
    """Segments stepped together."""
    seed: int = 0
    """Seeds the segment draws and the action sampling; give each worker its own."""
    sim_cfg: SimConfig = field(default_factory=SimConfig)
    reward_cfg: RewardConfig = field(default_factory=RewardConfig)
    obs_cfg: ObservationConfig = field(default_factory=ObservationConfig)
    net_cfg: NetworkConfig = field(default_factory=NetworkConfig)
    """The actor's architecture (must match the weights sent each round)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "ds", os.fspath(self.ds))
        object.__setattr__(self, "segment_ids", tuple(self.segment_ids))
        if not self.segment_ids or self.num_envs < 1:
            raise ValueError("a worker spec needs at least one segment and num_envs >= 1")


def cpu_state(state: PolicyState, copy: bool = False) -> dict[str, torch.Tensor]:
    """The weights detached on the CPU (``copy``: always new tensors, never views of ``state``)."""
    return {k: v.detach().to("cpu", copy=copy) for k, v in state.items()}


# ------------------------------------------------------------------------------ worker body


class RolloutActor:
    """The worker body of every engine: a CPU :class:`RolloutWorker` and a local actor.

    Torch runs with one CPU thread inside (restored after, so an in-process actor leaves the
    learner's thread count alone), and building the actor does not draw from the global RNG."""

    def __init__(self, spec: WorkerSpec) -> None:
        self.spec = spec
        with cpu_threads("cpu", 1), torch.random.fork_rng(devices=[]):
            self.worker = RolloutWorker(
                spec.ds,
                spec.split,
                list(spec.segment_ids),
                spec.num_envs,
                spec.sim_cfg,
                spec.reward_cfg,
                spec.obs_cfg,
                spec.seed,
                "cpu",
            )
            self.actor = Actor(spec.obs_cfg, spec.net_cfg).eval().requires_grad_(False)
        self.generator = torch.Generator().manual_seed((spec.seed ^ _SAMPLING_SALT) % (1 << 63))

    def ready(self) -> int:
        """The number of envs (a cheap call that waits for construction, e.g. of a Ray actor)."""
        return self.spec.num_envs

    def _act(self, obs: Observation) -> torch.Tensor:
        """(B, 2) unit actions sampled from the actor (normal tensors, not inference ones)."""
        with torch.inference_mode():
            unit = self.actor.sample(obs, self.generator)[0]
        return unit.clone()

    def run_round(self, policy_state: PolicyState, num_steps: int) -> RoundResult:
        """Load ``policy_state`` and step every env ``num_steps`` times -> num_steps * num_envs
        transitions (step-major rows) and the episodes finished since the last round."""
        with cpu_threads("cpu", 1):
            self.actor.load_state_dict(cpu_state(policy_state))
            transitions = self.worker.run(self._act, num_steps)
        return transitions, self.worker.take_stats()

    def state_dict(self) -> dict[str, Any]:
        """The rollout worker's state (episodes, RNG, counts) and the sampling generator's."""
        return {"worker": self.worker.state_dict(), "generator": self.generator.get_state()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`: the next round continues as the saved worker's would."""
        with cpu_threads("cpu", 1):
            self.worker.load_state_dict(state["worker"])
        self.generator.set_state(state["generator"])


# ------------------------------------------------------------------------------ pools


@runtime_checkable
class WorkerPool(Protocol):
    """Rollout workers driven one round at a time (see the module docstring)."""

    @property
    def num_workers(self) -> int: ...

    @property
    def in_flight(self) -> bool:
        """Whether a dispatched round awaits :meth:`collect`."""
        ...

    def dispatch(self, policy_state: PolicyState, num_steps: int) -> None:
        """Start one round of ``num_steps`` steps on every worker with these weights."""
        ...

    def collect(self) -> list[RoundResult]:
        """Wait for the dispatched round -> one result per worker, in worker order."""
        ...

    def state_dicts(self) -> list[dict[str, Any]]:
        """Every worker's :meth:`RolloutActor.state_dict` (no round in flight)."""
        ...

    def load_state_dicts(self, states: Sequence[Mapping[str, Any]]) -> None:
        """Restore :meth:`state_dicts` (no round in flight)."""
        ...

    def close(self) -> None:
        """Stop the workers (idempotent)."""
        ...

    def __enter__(self) -> WorkerPool: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


_Pool = TypeVar("_Pool", bound="_PoolBase")


class _PoolBase:
    """Bookkeeping shared by the pools: the round in flight, the closed flag, ``with``."""

    _num_workers = 0
    _in_flight = False
    _closed = False

    @property
    def num_workers(self) -> int:
        return self._num_workers

    @property
    def in_flight(self) -> bool:
        return self._in_flight

    def _check(self, *, in_flight: bool) -> None:
        if self._closed:
            raise RuntimeError("the worker pool is closed")
        if self._in_flight != in_flight:
            what = "no round was dispatched" if in_flight else "a dispatched round is not collected"
            raise RuntimeError(f"{type(self).__name__}: {what}")

    def _check_states(self, states: Sequence[Mapping[str, Any]]) -> None:
        self._check(in_flight=False)
        if len(states) != self._num_workers:
            raise ValueError(f"{len(states)} worker states for {self._num_workers} workers")

    def close(self) -> None:  # pragma: no cover - overridden
        self._closed = True

    def __enter__(self: _Pool) -> _Pool:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class InlinePool(_PoolBase):
    """The workers live in the learner's process; :meth:`collect` runs the dispatched round."""

    def __init__(self, specs: Sequence[WorkerSpec]) -> None:
        self.actors = [RolloutActor(spec) for spec in specs]
        self._num_workers = len(self.actors)
        self._request: tuple[dict[str, torch.Tensor], int] | None = None

    def dispatch(self, policy_state: PolicyState, num_steps: int) -> None:
        """Record the round (with a copy of the weights: the learner may update them in place
        before :meth:`collect`)."""
        self._check(in_flight=False)
        self._request = (cpu_state(policy_state, copy=True), num_steps)
        self._in_flight = True

    def collect(self) -> list[RoundResult]:
        self._check(in_flight=True)
        assert self._request is not None
        (state, num_steps), self._request = self._request, None
        self._in_flight = False
        out = []
        for i, actor in enumerate(self.actors):
            try:
                out.append(actor.run_round(state, num_steps))
            except Exception as exc:
                raise RolloutWorkerError(f"rollout worker {i} failed: {exc!r}") from exc
        return out

    def state_dicts(self) -> list[dict[str, Any]]:
        self._check(in_flight=False)
        return [actor.state_dict() for actor in self.actors]

    def load_state_dicts(self, states: Sequence[Mapping[str, Any]]) -> None:
        self._check_states(states)
        for actor, state in zip(self.actors, states, strict=True):
            actor.load_state_dict(state)

    def close(self) -> None:
        self._closed, self._request, self._in_flight = True, None, False


# ------------------------------------------------------------------------------ processes


def _reply(conn: Connection, status: str, payload: Any) -> None:
    """Send ``(status, payload)``; a payload that does not pickle is sent as an error."""
    try:
        data = pickle.dumps((status, payload), protocol=pickle.HIGHEST_PROTOCOL)
    except Exception:
        data = pickle.dumps(("error", traceback.format_exc()))
    conn.send_bytes(data)


def _worker_main(conn: Connection, spec: WorkerSpec) -> None:
    """A worker process: build the actor, then answer ``(method, args)`` commands until
    ``close`` (or the learner's end of the pipe closes)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the learner's to handle
    torch.set_num_threads(1)
    try:
        actor = RolloutActor(spec)
    except Exception:
        _reply(conn, "error", traceback.format_exc())
        return
    _reply(conn, "ok", None)
    while True:
        try:
            method, args = pickle.loads(conn.recv_bytes())
        except (EOFError, OSError):
            return
        if method == "close":
            return
        try:
            result = getattr(actor, method)(*args)
        except Exception:
            _reply(conn, "error", traceback.format_exc())
        else:
            _reply(conn, "ok", result)


class ProcessPool(_PoolBase):
    """One ``spawn`` process per spec, each a :class:`RolloutActor` answering commands over a
    pipe (requests and replies pickled; one request in flight per worker)."""

    def __init__(self, specs: Sequence[WorkerSpec]) -> None:
        start = time.perf_counter()
        ctx = mp.get_context("spawn")
        self.processes: list[Any] = []
        self._conns: list[Connection] = []
        self._num_workers = len(specs)
        try:
            for i, spec in enumerate(specs):
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=_worker_main, args=(child, spec), name=f"bcsac-rollout-{i}", daemon=True
                )
                proc.start()
                child.close()
                self.processes.append(proc)
                self._conns.append(parent)
            self._gather()
        except BaseException:
            self.close()
            raise
        log.info(
            "%d rollout worker processes ready in %.1f s", len(specs), time.perf_counter() - start
        )

    @property
    def pids(self) -> list[int]:
        """The worker processes' ids."""
        return [int(p.pid) for p in self.processes]

    def _dead(self, i: int) -> RolloutWorkerError:
        proc = self.processes[i]
        proc.join(timeout=1.0)
        return RolloutWorkerError(
            f"rollout worker {i} (pid {proc.pid}) died (exit code {proc.exitcode})"
        )

    def _send(self, data: bytes) -> None:
        """The same pickled request to every worker."""
        for i, conn in enumerate(self._conns):
            try:
                conn.send_bytes(data)
            except OSError as exc:
                raise self._dead(i) from exc

    def _receive(self, i: int) -> tuple[str, Any]:
        """Worker i's next reply; RolloutWorkerError when it died first."""
        conn, proc = self._conns[i], self.processes[i]
        ready = wait([conn, proc.sentinel])
        if conn not in ready and not conn.poll():
            raise self._dead(i)
        try:
            status, payload = pickle.loads(conn.recv_bytes())
        except (EOFError, OSError) as exc:
            raise self._dead(i) from exc
        return status, payload

    def _gather(self) -> list[Any]:
        """Every worker's reply, in order; the first error is raised after all have replied."""
        out: list[Any] = []
        error: RolloutWorkerError | None = None
        for i in range(len(self._conns)):
            try:
                status, payload = self._receive(i)
            except RolloutWorkerError as exc:
                error = error or exc
                continue
            if status != "ok":
                error = error or RolloutWorkerError(f"rollout worker {i} failed:\n{payload}")
            out.append(payload)
        if error is not None:
            raise error
        return out

    def _call(self, method: str, *args: Any) -> list[Any]:
        self._send(pickle.dumps((method, args), protocol=pickle.HIGHEST_PROTOCOL))
        return self._gather()

    def dispatch(self, policy_state: PolicyState, num_steps: int) -> None:
        """Send the round to every worker and return (the weights are pickled here)."""
        self._check(in_flight=False)
        args = (cpu_state(policy_state), num_steps)
        self._send(pickle.dumps(("run_round", args), protocol=pickle.HIGHEST_PROTOCOL))
        self._in_flight = True

    def collect(self) -> list[RoundResult]:
        self._check(in_flight=True)
        self._in_flight = False
        return self._gather()

    def state_dicts(self) -> list[dict[str, Any]]:
        self._check(in_flight=False)
        return self._call("state_dict")

    def load_state_dicts(self, states: Sequence[Mapping[str, Any]]) -> None:
        self._check_states(states)
        for i, (conn, state) in enumerate(zip(self._conns, states, strict=True)):
            try:
                conn.send_bytes(pickle.dumps(("load_state_dict", (state,))))
            except OSError as exc:
                raise self._dead(i) from exc
        self._gather()

    def close(self, timeout_s: float = 5.0) -> None:
        """Ask the workers to exit (terminate them when a round is in flight or they linger),
        then reap them. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if not self._in_flight:
            for conn in self._conns:
                with contextlib.suppress(OSError):
                    conn.send_bytes(pickle.dumps(("close", ())))
        for proc in self.processes:
            proc.join(timeout=0.0 if self._in_flight else timeout_s)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=timeout_s)
            if proc.is_alive():  # pragma: no cover - ignores SIGTERM
                proc.kill()
                proc.join()
        for conn in self._conns:
            conn.close()
        self._in_flight = False


# ------------------------------------------------------------------------------ Ray


class RayPool(_PoolBase):
    """One ``ray.remote(num_cpus=1)`` :class:`RolloutActor` per spec. Ray is started when it is
    not running (on ``RAY_ADDRESS`` when set) and shut down on :meth:`close` only then."""

    def __init__(self, specs: Sequence[WorkerSpec]) -> None:
        start = time.perf_counter()
        self._ray, self._started_ray = start_ray(len(specs))
        self._num_workers = len(specs)
        self._refs: list[Any] = []
        self.actors: list[Any] = []
        try:
            remote: Any = self._ray.remote(num_cpus=1)(RolloutActor)
            self.actors = [remote.remote(spec) for spec in specs]
            self._get([actor.ready.remote() for actor in self.actors])
        except BaseException:
            self.close()
            raise
        log.info("%d rollout Ray actors ready in %.1f s", len(specs), time.perf_counter() - start)

    def _get(self, refs: list[Any]) -> list[Any]:
        """The values of ``refs`` (one per worker), in order; the first error is raised after
        all have finished."""
        exceptions = self._ray.exceptions
        out: list[Any] = []
        error: RolloutWorkerError | None = None
        for i, ref in enumerate(refs):
            try:
                out.append(self._ray.get(ref))
            except exceptions.RayActorError as exc:
                error = error or RolloutWorkerError(f"rollout worker {i} (Ray actor) died: {exc}")
            except exceptions.RayError as exc:
                error = error or RolloutWorkerError(f"rollout worker {i} failed:\n{exc}")
        if error is not None:
            raise error
        return out

    def dispatch(self, policy_state: PolicyState, num_steps: int) -> None:
        """Put the weights in the object store once and start the round on every actor."""
        self._check(in_flight=False)
        state = self._ray.put(cpu_state(policy_state))
        self._refs = [actor.run_round.remote(state, num_steps) for actor in self.actors]
        self._in_flight = True

    def collect(self) -> list[RoundResult]:
        self._check(in_flight=True)
        refs, self._refs, self._in_flight = self._refs, [], False
        return self._get(refs)

    def state_dicts(self) -> list[dict[str, Any]]:
        self._check(in_flight=False)
        return self._get([actor.state_dict.remote() for actor in self.actors])

    def load_state_dicts(self, states: Sequence[Mapping[str, Any]]) -> None:
        self._check_states(states)
        refs = [a.load_state_dict.remote(s) for a, s in zip(self.actors, states, strict=True)]
        self._get(refs)

    def close(self) -> None:
        """Kill the actors (and shut Ray down when this pool started it). Idempotent."""
        if self._closed:
            return
        self._closed, self._refs, self._in_flight = True, [], False
        for actor in self.actors:
            try:
                self._ray.kill(actor)
            except Exception:  # pragma: no cover - already gone
                log.debug("could not kill a rollout actor", exc_info=True)
        if self._started_ray:
            self._ray.shutdown()


def make_pool(engine: str, specs: Sequence[WorkerSpec], in_process: bool = False) -> WorkerPool:
    """The pool of ``specs`` (one worker each): :class:`InlinePool` when ``in_process``, else
    :class:`ProcessPool` for engine local and :class:`RayPool` for engine ray."""
    check_engine(engine)
    if not specs:
        raise ValueError("a worker pool needs at least one worker spec")
    if in_process:
        return InlinePool(specs)
    if engine == "ray":
        return RayPool(specs)
    return ProcessPool(specs)
