"""Demo workers: logged segments with inferred actions -> demonstration :class:`Transitions`.

The expert's inferred actions (``scene.expert_actions``) are replayed through the closed-loop
:class:`~bcsac.sim.env.Simulator` from the fitted start state, so observations, rewards and
actions are exactly what a rollout of the expert policy sees (the same format as the rollout
workers' transitions; the paper (docs/training.md): "log states, inferred actions, rewards").

**Perturbed demonstrations** (DART, Laskey et al. 2017; ChauffeurNet, Bansal et al. 2018): the
expert replay alone never leaves the log, so behaviour cloning never sees how to come back to
it. With a :class:`DemoNoise`, a share of the episodes executes the closed-loop
:class:`~bcsac.sim.policies.TrackerPolicy`'s action plus temporally correlated noise
(:func:`ou_noise`), and every visited state is labelled with the tracker's *clean* action
there: the stored ``action`` is the label, while reward and next observation follow the
executed action. The other episodes are the expert replay, which is exactly what the tracker
drives without noise (its feedback is 0 on the replay), so every label comes from one
controller.

Rows are step-major: row ``t * B + b`` is step t of segment b (only segments with actions).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import torch

from bcsac.errors import ConfigError, DataError, RequestError
from bcsac.sim.build import build_scenes, select_segments
from bcsac.sim.config import ObservationConfig, RewardConfig, SimConfig
from bcsac.sim.env import Simulator
from bcsac.sim.load import read_split
from bcsac.sim.observations import Observation
from bcsac.sim.policies import TrackerPolicy
from bcsac.sim.scene import Scene
from bcsac.training.transitions import Transitions, cat_observations, unit_actions

__all__ = ["DemoNoise", "DemoRollout", "DemoWorker", "demo_rollout", "demo_transitions", "ou_noise"]

log = logging.getLogger(__name__)

NOISE_SEED_SALT = 0x6E6F697365
"""Mixed into the demo worker's seed for its noise generator (its order generator uses the seed
itself), so the two streams differ."""


@dataclass(frozen=True)
class DemoNoise:
    """How demo episodes are perturbed (see :class:`bcsac.training.config.TrainConfig`'s
    ``demo_*`` fields, which set these)."""

    perturb_fraction: float = 0.0
    """Probability that an episode is perturbed (0: every episode is the expert replay)."""
    steer_rad: float = 0.05
    """Stationary standard deviation of the steering noise, rad."""
    accel_mps2: float = 1.0
    """Stationary standard deviation of the acceleration noise, m/s^2."""
    correlation_steps: float = 15.0
    """Correlation time of the noise in steps (15: 1 s at 15 Hz): the lag-1 correlation is
    exp(-1 / this) (0: white noise)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.perturb_fraction <= 1.0:
            raise ConfigError(f"perturb_fraction must be in [0, 1], not {self.perturb_fraction}")
        if min(self.steer_rad, self.accel_mps2, self.correlation_steps) < 0:
            raise ConfigError("noise scales and correlation_steps must be >= 0")


def ou_noise(
    batch: int,
    steps: int,
    std: tuple[float, float],
    correlation_steps: float,
    generator: torch.Generator,
) -> torch.Tensor:
    """(batch, steps, 2) float32 zero-mean Ornstein-Uhlenbeck noise on the CPU, stationary from
    the first step: n_0 ~ N(0, std^2), n_t = rho n_{t-1} + sqrt(1 - rho^2) std eps_t, with
    rho = exp(-1 / correlation_steps) (0 for white noise). ``std`` = (steer_rad, accel_mps2)."""
    rho = math.exp(-1.0 / correlation_steps) if correlation_steps > 0 else 0.0
    eps = torch.randn(batch, steps, 2, generator=generator)
    scale = torch.tensor(std, dtype=torch.float32)
    out = torch.empty_like(eps)
    out[:, 0] = eps[:, 0]
    innovation = math.sqrt(1.0 - rho**2)
    for t in range(1, steps):
        out[:, t] = rho * out[:, t - 1] + innovation * eps[:, t]
    return out * scale


@dataclass(frozen=True)
class DemoRollout:
    """Demo episodes of B' segments (those with actions) and their transitions."""

    transitions: Transitions
    """B' * T rows, step-major; ``action`` = unit(label)."""
    segment_id: tuple[str, ...]
    """(B',) the segments, in row order."""
    ego: torch.Tensor
    """(B', T + 1, 4) visited ego states x_m, y_m, heading_rad, speed_mps."""
    label: torch.Tensor
    """(B', T, 2) env actions stored (steer_rad, accel_mps2): the tracker's clean action in
    perturbed episodes, the expert's in the others."""
    executed: torch.Tensor
    """(B', T, 2) env actions applied (before the simulator's clipping)."""
    perturbed: torch.Tensor
    """(B',) bool: the episode was perturbed."""


@torch.no_grad()
def demo_rollout(
    scene: Scene,
    sim_cfg: SimConfig | None = None,
    reward_cfg: RewardConfig | None = None,
    obs_cfg: ObservationConfig | None = None,
    *,
    noise: DemoNoise | None = None,
    generator: torch.Generator | None = None,
    terminate_on_failure: bool = False,
) -> DemoRollout:
    """Demo episodes of every segment of ``scene`` with ``has_actions``: the expert replay, or
    with ``noise`` (and its ``generator``, which draws which episodes are perturbed and their
    noise, on the CPU) a share of perturbed tracker episodes. See the module docstring.

    ``terminate_on_failure`` marks collision or off-road steps terminal (default: none is)."""
    sim_cfg, obs_cfg = sim_cfg or SimConfig(), obs_cfg or ObservationConfig()
    keep = torch.nonzero(scene.has_actions.cpu()).flatten()
    if keep.numel() == 0:
        return _empty(scene, obs_cfg)
    if keep.numel() < scene.batch_size:
        scene = scene.take(keep)
    n_b, n_t = scene.batch_size, scene.num_steps
    perturbed = torch.zeros(n_b, dtype=torch.bool)
    offsets = torch.zeros(n_b, n_t, 2)
    if noise is not None and noise.perturb_fraction > 0:
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        perturbed = torch.rand(n_b, generator=gen) < noise.perturb_fraction
        std = (noise.steer_rad, noise.accel_mps2)
        offsets = ou_noise(n_b, n_t, std, noise.correlation_steps, gen)
    return _run(scene, sim_cfg, reward_cfg, obs_cfg, perturbed, offsets, terminate_on_failure)


def _empty(scene: Scene, obs_cfg: ObservationConfig) -> DemoRollout:
    n_t, dev = scene.num_steps, scene.device
    actions = torch.zeros(0, n_t, 2, device=dev)
    return DemoRollout(
        transitions=Transitions.empty(obs_cfg, dev),
        segment_id=(),
        ego=torch.zeros(0, n_t + 1, 4, device=dev),
        label=actions,
        executed=actions,
        perturbed=torch.zeros(0, dtype=torch.bool, device=dev),
    )


def _run(
    scene: Scene,
    sim_cfg: SimConfig,
    reward_cfg: RewardConfig | None,
    obs_cfg: ObservationConfig,
    perturbed: torch.Tensor,
    offsets: torch.Tensor,
    terminate_on_failure: bool,
) -> DemoRollout:
    """The episodes of :func:`demo_rollout`: perturbed (B,) bool, offsets (B, T, 2) noise."""
    sim = Simulator(scene, sim_cfg, reward_cfg, obs_cfg)
    tracker = TrackerPolicy.for_sim(sim_cfg)
    perturbed, offsets = perturbed.to(scene.device), offsets.to(scene.device, sim.ego.dtype)
    any_perturbed = bool(perturbed.any())
    first = sim.reset()
    assert first is not None
    observations: list[Observation] = [first]
    states, labels, executed, rewards, terminals = [sim.ego], [], [], [], []
    for t in range(scene.num_steps):
        label = act = scene.expert_actions[:, t]
        if any_perturbed:
            clean = tracker.act(scene, t, sim.ego, None)
            noisy = tracker.clip(clean + offsets[:, t], sim.ego[:, 3], scene.dt_s)
            label = torch.where(perturbed[:, None], clean, label)
            act = torch.where(perturbed[:, None], noisy, act)
        result = sim.step(act)
        assert result.obs is not None
        observations.append(result.obs)
        states.append(result.ego)
        labels.append(label)
        executed.append(act)
        rewards.append(result.reward.float())
        failed = result.metrics.collision | result.metrics.offroad
        terminals.append(failed if terminate_on_failure else torch.zeros_like(failed))
    label_bt = torch.stack(labels, dim=1)
    transitions = Transitions(
        obs=cat_observations(observations[:-1]),
        action=unit_actions(label_bt, sim_cfg).transpose(0, 1).reshape(-1, 2),
        reward=torch.cat(rewards),
        next_obs=cat_observations(observations[1:]),
        terminal=torch.cat(terminals),
    )
    return DemoRollout(
        transitions,
        scene.segment_id,
        torch.stack(states, dim=1),
        label_bt,
        torch.stack(executed, dim=1),
        perturbed,
    )


def demo_transitions(
    scene: Scene,
    sim_cfg: SimConfig | None = None,
    reward_cfg: RewardConfig | None = None,
    obs_cfg: ObservationConfig | None = None,
    *,
    noise: DemoNoise | None = None,
    generator: torch.Generator | None = None,
    terminate_on_failure: bool = False,
) -> Transitions:
    """The transitions of :func:`demo_rollout`: B' * T rows (obs_t, unit(label_t), r_{t+1},
    obs_{t+1}), step-major, on the scene's device; without ``noise`` the expert replay."""
    return demo_rollout(
        scene,
        sim_cfg,
        reward_cfg,
        obs_cfg,
        noise=noise,
        generator=generator,
        terminate_on_failure=terminate_on_failure,
    ).transitions


class DemoWorker:
    """Cycles through ``segment_ids`` of ``split`` (those with inferred ego actions) in a seeded
    shuffled order, ``batch_segments`` at a time; :meth:`next_chunk` returns the demo
    transitions of the next batch (:func:`demo_rollout`, perturbed by ``noise`` if given, each
    chunk with fresh noise from a generator seeded by ``seed``, so every pass over the segments
    perturbs other episodes differently). The split's arrays are read once, at construction;
    each chunk builds its batch's scene (about 12 ms per segment on one CPU core) and replays it.
    """

    def __init__(
        self,
        ds: Path | str,
        split: str = "train",
        segment_ids: list[str] | None = None,
        batch_segments: int = 64,
        sim_cfg: SimConfig | None = None,
        reward_cfg: RewardConfig | None = None,
        obs_cfg: ObservationConfig | None = None,
        seed: int = 0,
        device: torch.device | str = "cpu",
        *,
        terminate_on_failure: bool = False,
        noise: DemoNoise | None = None,
    ) -> None:
        if batch_segments < 1:
            raise RequestError(f"batch_segments must be at least 1, not {batch_segments}")
        self.sim_cfg, self.reward_cfg = sim_cfg or SimConfig(), reward_cfg or RewardConfig()
        self.obs_cfg = obs_cfg or ObservationConfig()
        self.batch_segments, self.device = batch_segments, torch.device(device)
        self.terminate_on_failure, self.noise = terminate_on_failure, noise
        self._arrays, self._actions, ids = read_split(ds, split, segment_ids)
        self.segment_ids = _with_actions(ids, self._actions, f"split {split!r} of {ds}")
        self.num_steps = int(self._arrays.x_m.shape[2]) - 1
        self._gen = torch.Generator()
        self._gen.manual_seed(seed)
        self._noise_gen = torch.Generator()
        self._noise_gen.manual_seed(seed ^ NOISE_SEED_SALT)
        self._order: list[int] = []
        self._pos = 0
        self.epoch = 0
        """Completed passes over the segments."""
        self.episodes = 0
        """Demo episodes returned so far."""
        self.perturbed_episodes = 0
        """Of which perturbed."""

    @property
    def transitions_per_epoch(self) -> int:
        """Transitions of one pass: segments with actions x T."""
        return len(self.segment_ids) * self.num_steps

    def next_batch_ids(self) -> list[str]:
        """The segment ids of the next chunk (advances the order)."""
        if self._pos >= len(self._order):
            if self._order:
                self.epoch += 1
            self._order = torch.randperm(len(self.segment_ids), generator=self._gen).tolist()
            self._pos = 0
        rows = self._order[self._pos : self._pos + self.batch_segments]
        self._pos += len(rows)
        return [self.segment_ids[i] for i in rows]

    def next_chunk(self) -> Transitions:
        """Demo transitions of the next batch of segments (batch x T rows)."""
        ids = self.next_batch_ids()
        scene = build_scenes(
            select_segments(self._arrays, ids),
            self._actions,
            self.sim_cfg,
            self.device,
            obs_cfg=self.obs_cfg,
        )
        out = demo_rollout(
            scene,
            self.sim_cfg,
            self.reward_cfg,
            self.obs_cfg,
            noise=self.noise,
            generator=self._noise_gen,
            terminate_on_failure=self.terminate_on_failure,
        )
        self.episodes += len(out.segment_id)
        self.perturbed_episodes += int(out.perturbed.sum())
        return out.transitions

    def state_dict(self) -> dict[str, Any]:
        return {
            "generator": self._gen.get_state(),
            "noise_generator": self._noise_gen.get_state(),
            "order": list(self._order),
            "pos": self._pos,
            "epoch": self.epoch,
            "segment_ids": list(self.segment_ids),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (ValueError for another segment list)."""
        if list(state["segment_ids"]) != self.segment_ids:
            raise ValueError("the state was saved for another list of demo segments")
        self._gen.set_state(state["generator"])
        if "noise_generator" in state:  # absent in states saved before perturbed demos
            self._noise_gen.set_state(state["noise_generator"])
        self._order, self._pos = list(state["order"]), int(state["pos"])
        self.epoch = int(state["epoch"])


def _with_actions(ids: list[str], actions: pa.Table | None, where: str) -> list[str]:
    """``ids`` that have an ego row in the ``actions`` table (ValueError when none has)."""
    have = set() if actions is None else set(pc.unique(actions["segment_id"]).to_pylist())
    kept = [s for s in ids if s in have]
    if not kept:
        raise DataError(f"no segment of {where} has inferred actions; run bcsac infer-actions")
    if len(kept) < len(ids):
        log.warning(
            "%d of %d demo segments have no inferred actions", len(ids) - len(kept), len(ids)
        )
    return kept
