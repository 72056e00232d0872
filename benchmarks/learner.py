"""Learner and rollout throughput of ``bcsac train`` (issues #6 and #12).

In one process, on the same replay contents, the same weights and the same batches
(``TrainConfig()`` defaults: the small Perceiver encoder, (256, 256) heads, batch 64 for RL and
imitation, 256 for BC), one torch thread:

* **BC-SAC learner**: the schedule of ``Learner.next_kind`` (8 RL updates, then 1 imitation
  update) -> gradient steps/s, for
  - ``fast``: ``bcsac.training.learner.Learner`` as it is;
  - ``baseline``: the learner before issue #12, rebuilt here from the same weights: torch's
    ``nn.MultiheadAttention`` in the encoders, Adam's per-parameter loop, and the SAC update in
    two passes (critic step, then the actor against the stepped critic, which runs its encoder
    again);
  and the ratio fast / baseline;
* **bare SAC update** (no imitation step, no scheduling) -> gradient steps/s; issue #6's target
  is BC-SAC >= 0.8 x bare SAC;
* **BC update** at the BC batch (256): fast and baseline;
* **the floating-point work** of one update of each kind (multiply-adds of the matrix products,
  x 2), the rate achieved, and the machine's own one-thread rate on a 2048^3 matrix product: the
  update rate that rate would allow if every product ran at it (a ceiling no scheduling beats);
* **rollouts**: ``RolloutActor.run_round`` (the worker body of every engine: one batched actor
  pass per step for all ``--envs`` segments) -> ego steps/s, against the same worker stepping the
  same segments with a constant action and no network (the bare simulator with observations).

The replays are filled from a small synthetic dataset built once (cached with ``--cache``).

Usage:  python benchmarks/learner.py [--updates 90] [--reps 3] [--envs 256] [--cache DIR]
                                    [--compile]

``--compile`` also times the actor encoder's forward and backward pass under ``torch.compile``.
"""

from __future__ import annotations

import argparse
import copy
import shutil
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.func import functional_call
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry

from bcsac.ingest.pipeline import ingest
from bcsac.inverse_dynamics.pipeline import infer_actions
from bcsac.sim.config import ObservationConfig
from bcsac.sim.selection import split_segment_ids
from bcsac.synth import SynthConfig
from bcsac.synth.corpus import write_corpus
from bcsac.training.actions import to_env
from bcsac.training.config import TrainConfig
from bcsac.training.demos import DemoWorker
from bcsac.training.encoder import Attention
from bcsac.training.engines import RolloutActor, WorkerSpec
from bcsac.training.learner import Learner
from bcsac.training.losses import actor_loss, alpha_loss, bc_loss, critic_loss, soft_q_target
from bcsac.training.networks import polyak_update
from bcsac.training.replay import ReplayBuffer
from bcsac.training.transitions import Transitions

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import median_s  # noqa: E402


def make_dataset(root: Path) -> Path:
    ds = root / "learner-bench-ds"
    if (ds / ".complete").is_file():
        return ds
    shutil.rmtree(ds, ignore_errors=True)
    write_corpus(root / "learner-bench-logs", SynthConfig(num_logs=8, minutes=1.0, seed=5), "mcap")
    ingest(root / "learner-bench-logs", ds, workers=2)
    infer_actions(ds, workers=2)
    (ds / ".complete").write_text("ok")
    return ds


# ----------------------------------------------------------------------------- the baseline


class _TorchAttention(nn.Module):
    """The encoder's attention before #12: ``nn.MultiheadAttention``, loaded with the weights of
    an :class:`Attention` (the two share parameter names)."""

    def __init__(self, fast: Attention, d_model: int) -> None:
        super().__init__()
        self.mha = nn.MultiheadAttention(d_model, fast.num_heads, batch_first=True)
        self.mha.load_state_dict(fast.state_dict())

    def forward(
        self,
        x: torch.Tensor,
        context: torch.Tensor | None = None,
        ignore: torch.Tensor | None = None,
    ) -> torch.Tensor:
        kv = x if context is None else context
        return self.mha(x, kv, kv, key_padding_mask=ignore, need_weights=False)[0]


def _with_torch_attention(net: nn.Module) -> nn.Module:
    net = copy.deepcopy(net)
    for block in [m for m in net.modules() if hasattr(m, "attn")]:
        block.attn = _TorchAttention(block.attn, block.norm_q.normalized_shape[0])
    return net


class BaselineLearner:
    """The update of ``Learner`` before #12, on copies of ``fast``'s networks (same weights)."""

    def __init__(self, fast: Learner) -> None:
        self.cfg, self.fast = fast.cfg, fast
        self.generator = torch.Generator().manual_seed(fast.cfg.seed + 1)
        if fast.cfg.algo == "bc":
            self.policy = _with_torch_attention(fast.policy)
            self.opt = {"bc": torch.optim.Adam(self.policy.parameters(), lr=fast.cfg.bc_lr)}
            return
        self.actor = _with_torch_attention(fast.actor)
        self.critic = _with_torch_attention(fast.critic)
        self.target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = fast.log_alpha.detach().clone().requires_grad_(True)
        adam = torch.optim.Adam
        self.opt = {
            "actor": adam(self.actor.parameters(), lr=fast.cfg.actor_lr),
            "critic": adam(self.critic.parameters(), lr=fast.cfg.critic_lr),
            "il": adam(self.actor.parameters(), lr=fast.cfg.il_lr),
            "alpha": adam([self.log_alpha], lr=fast.cfg.alpha_lr),
        }

    def _step(self, key: str, loss: torch.Tensor) -> None:
        self.opt[key].zero_grad(set_to_none=True)
        loss.backward()
        self.opt[key].step()

    def rl_update(self, batch: Transitions) -> None:
        alpha, gen = self.log_alpha.detach().exp(), self.generator
        with torch.no_grad():
            next_action, next_logp = self.actor.sample(batch.next_obs, gen)
            nq1, nq2 = self.target(batch.next_obs, next_action)
            y = soft_q_target(
                batch.reward, batch.terminal, nq1, nq2, next_logp, alpha, self.cfg.discount
            )
        self._step("critic", critic_loss(*self.critic(batch.obs, batch.action), y))
        action, log_prob = self.actor.sample(batch.obs, gen)
        frozen = {name: p.detach() for name, p in self.critic.named_parameters()}
        q1, q2 = functional_call(self.critic, frozen, (batch.obs, action))
        self._step("actor", actor_loss(log_prob, q1, q2, alpha))
        self._step("alpha", alpha_loss(self.log_alpha, log_prob.detach(), self.cfg.target_entropy))
        polyak_update(self.target, self.critic, self.cfg.tau)

    def il_update(self, batch: Transitions) -> None:
        log_prob = self.actor.log_prob(batch.obs, batch.action)
        self._step("il", -self.cfg.imitation_weight * log_prob.mean())

    def bc_update(self, batch: Transitions) -> None:
        logits = self.policy(batch.obs)
        target = self.fast.policy.grid.index_of(to_env(batch.action, self.fast.sim_cfg))
        self._step("bc", bc_loss(logits, target))


# ----------------------------------------------------------------------------- measurement


class _Flops(TorchDispatchMode):
    """Counts the floating-point operations of the matrix products torch dispatches."""

    def __init__(self) -> None:
        super().__init__()
        self.total = Counter[str]()

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        packet = func._overloadpacket
        if packet in flop_registry:
            shape = torch.utils._pytree.tree_map(
                lambda x: x.shape if isinstance(x, torch.Tensor) else x, (args, kwargs, out)
            )
            self.total[str(packet)] += flop_registry[packet](
                *shape[0], **shape[1], out_val=shape[2]
            )
        return out


def flops_of(fn: Callable[[], object]) -> float:
    counter = _Flops()
    with counter:
        fn()
    return float(sum(counter.total.values()))


def matmul_gflops(n: int = 2048, reps: int = 5) -> float:
    """This thread's rate on one n x n x n float32 matrix product (GFLOP/s, median)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    return 2 * n**3 / median_s(lambda: a @ b, reps) / 1e9


def learner_rates(
    args: argparse.Namespace, ds: Path, batches: dict[str, list[Transitions]]
) -> None:
    """The learner half of the report (module docstring)."""
    cfg, n = TrainConfig(), args.updates
    fast, bc_fast = Learner(cfg), Learner(TrainConfig(algo="bc"))
    base, bc_base = BaselineLearner(fast), BaselineLearner(bc_fast)
    rl, il, bc = batches["rl"], batches["il"], batches["bc"]

    def schedule(learner: Learner | BaselineLearner) -> Callable[[], None]:
        def run() -> None:
            for i in range(n):
                kind = "il" if (i + 1) % (cfg.il_every + 1) == 0 else "rl"
                getattr(learner, f"{kind}_update")(rl[i] if kind == "rl" else il[i])

        return run

    t = {
        "bc-sac fast": median_s(schedule(fast), args.reps),
        "bc-sac baseline": median_s(schedule(base), args.reps),
        "sac fast": median_s(lambda: [fast.rl_update(b) for b in rl], args.reps),
        "bc fast": median_s(lambda: [bc_fast.bc_update(b) for b in bc], args.reps),
        "bc baseline": median_s(lambda: [bc_base.bc_update(b) for b in bc], args.reps),
    }
    print(f"networks: TrainConfig() defaults, 1 torch thread, median of {args.reps} x {n} updates")
    for name, seconds in t.items():
        print(f"{name:<16}: {n / seconds:8.1f} gradient steps/s")
    print(f"BC-SAC fast / baseline : {t['bc-sac baseline'] / t['bc-sac fast']:6.2f}x")
    print(f"BC fast / baseline     : {t['bc baseline'] / t['bc fast']:6.2f}x")
    ratio = t["sac fast"] / t["bc-sac fast"]
    verdict = "PASS" if ratio >= 0.8 else "FAIL"
    print(f"BC-SAC / bare SAC      : {ratio:6.2f}x  (issue #6 target >= 0.8: {verdict})")
    work = {
        "rl": flops_of(lambda: fast.rl_update(rl[0])),
        "il": flops_of(lambda: fast.il_update(il[0])),
        "bc": flops_of(lambda: bc_fast.bc_update(bc[0])),
    }
    peak = matmul_gflops()
    mean_bcsac = (cfg.il_every * work["rl"] + work["il"]) / (cfg.il_every + 1)
    print(
        f"matrix-product work per update: RL {work['rl'] / 1e6:.0f} MFLOP, imitation "
        f"{work['il'] / 1e6:.0f}, BC (batch 256) {work['bc'] / 1e6:.0f}"
    )
    print(f"this thread's 2048^3 matrix product: {peak:.1f} GFLOP/s")
    achieved = mean_bcsac * n / t["bc-sac fast"] / 1e9
    print(
        f"BC-SAC fast achieves {achieved:.1f} GFLOP/s; at {peak:.1f} GFLOP/s on every product "
        f"the ceiling would be {peak * 1e9 / mean_bcsac:.0f} gradient steps/s"
    )


def rollout_rates(
    args: argparse.Namespace, spec: WorkerSpec, policy: dict[str, torch.Tensor]
) -> None:
    """The rollout half of the report (module docstring)."""
    steps = 8
    actor = RolloutActor(spec)
    bare = RolloutActor(spec)
    actor.run_round(policy, 2)  # episodes begun in both
    bare.worker.run(lambda obs: torch.zeros(obs.ego.shape[0], 2), 2)
    t_policy = median_s(lambda: actor.run_round(policy, steps), args.reps)
    t_bare = median_s(
        lambda: bare.worker.run(lambda obs: torch.zeros(obs.ego.shape[0], 2), steps), args.reps
    )
    obs = bare.worker._obs
    assert obs is not None
    t_pass = median_s(lambda: actor._act(obs), max(args.reps, 5))
    per = args.envs * steps
    print(f"rollouts, B = {args.envs} segments x {steps} steps, 1 thread:")
    print(f"  actor in the loop : {per / t_policy:8.0f} ego steps/s")
    print(f"  bare simulator    : {per / t_bare:8.0f} ego steps/s (constant action, no network)")
    print(f"  with / without    : {t_bare / t_policy:8.2f}x")
    print(
        f"  one actor pass over the {args.envs} scenes: {t_pass * 1e3:.1f} ms, alone a ceiling "
        f"of {args.envs / t_pass:.0f} ego steps/s"
    )


def compile_rates(args: argparse.Namespace, batch: Transitions) -> None:
    """``--compile``: the actor encoder's forward and backward pass, eager and compiled."""
    encoder = Learner(TrainConfig()).actor.encoder
    compiled = torch.compile(encoder)

    def pass_of(net: Callable[[Any], torch.Tensor]) -> Callable[[], None]:
        return lambda: net(batch.obs).sum().backward()

    start = time.perf_counter()
    pass_of(compiled)()
    print(f"torch.compile of the encoder: first call {time.perf_counter() - start:.1f} s")
    eager, fast = median_s(pass_of(encoder), 20), median_s(pass_of(compiled), 20)
    print(
        f"  encoder forward + backward, batch {batch.num}: eager {eager * 1e3:.2f} ms, "
        f"compiled {fast * 1e3:.2f} ms ({eager / fast:.2f}x)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--updates", type=int, default=90, help="updates per timed repetition")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--envs", type=int, default=256, help="segments per rollout worker")
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--compile", action="store_true", help="also time torch.compile's encoder")
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="bcsac-learnerbench-") as tmp:
        root = args.cache or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        ds = make_dataset(root)
        cfg, obs_cfg = TrainConfig(), ObservationConfig()
        ids = tuple(split_segment_ids(ds, "train"))
        spec = WorkerSpec(
            ds=str(ds), segment_ids=ids, num_envs=args.envs, obs_cfg=obs_cfg, net_cfg=cfg.network
        )
        policy = Learner(cfg).policy_state()
        replay, demos = ReplayBuffer(20_000, obs_cfg), ReplayBuffer(20_000, obs_cfg, seed=1)
        replay.insert(RolloutActor(spec).run_round(policy, 8)[0])
        demos.insert(DemoWorker(ds, "train", list(ids), batch_segments=8).next_chunk())
        start = time.perf_counter()
        batches = {
            "rl": [replay.sample(cfg.batch_size) for _ in range(args.updates)],
            "il": [demos.sample(cfg.batch_size) for _ in range(args.updates)],
            "bc": [demos.sample(cfg.bc_batch_size) for _ in range(args.updates)],
        }
        print(f"sampled {3 * args.updates} batches in {time.perf_counter() - start:.2f} s")
        learner_rates(args, ds, batches)
        rollout_rates(args, spec, policy)
        if args.compile:
            compile_rates(args, batches["rl"][0])


if __name__ == "__main__":
    main()
