"""Learned networks behind the simulator's :class:`~bcsac.sim.policies.Policy` protocol.

:class:`NetworkPolicy` drives with an :class:`Actor` (the deterministic action tanh(mean) by
default, or samples from a seeded generator) or a :class:`BCNet` (the arg-max class of its
:class:`ActionGrid`), and returns env actions (B, 2) = (steer_rad, accel_mps2) on the device of
the observation. The network's train/eval mode is left as it is (with dropout 0 both compute the
same).
"""

from __future__ import annotations

import torch

from bcsac.errors import RequestError
from bcsac.sim.config import SimConfig
from bcsac.sim.observations import Observation
from bcsac.sim.scene import Scene
from bcsac.training.actions import to_env
from bcsac.training.networks import Actor, BCNet

__all__ = ["NetworkPolicy"]


class NetworkPolicy:
    """A :class:`~bcsac.sim.policies.Policy` (``needs_observation`` True) for a trained network.

    ``sim_cfg`` gives the action bounds the actor's unit actions map onto (the BCNet's grid has
    its own). With ``deterministic=False`` an actor samples with a torch.Generator seeded with
    ``seed`` (made on the network's device at the first step).
    """

    needs_observation: bool = True

    def __init__(
        self,
        net: Actor | BCNet,
        name: str = "bc-sac",
        sim_cfg: SimConfig | None = None,
        deterministic: bool = True,
        seed: int = 0,
        bc_action: str = "mean",
    ) -> None:
        if not isinstance(net, Actor | BCNet):
            raise TypeError(f"NetworkPolicy drives an Actor or a BCNet, not {type(net).__name__}")
        self.net = net
        self.name = name
        self.sim_cfg = sim_cfg or SimConfig()
        self.deterministic = deterministic
        self.seed = seed
        self.bc_action = bc_action
        """How a BCNet picks its action (:meth:`BCNet.act`: mean, argmax or sample)."""
        self._generator: torch.Generator | None = None

    def _device(self) -> torch.device:
        return next(self.net.parameters()).device

    def generator(self) -> torch.Generator:
        """The sampling generator (seeded with ``seed`` when first made)."""
        if self._generator is None:
            self._generator = torch.Generator(device=self._device()).manual_seed(self.seed)
        return self._generator

    def act(self, scene: Scene, t: int, ego: torch.Tensor, obs: Observation | None) -> torch.Tensor:
        """(B, 2) env actions for the observation at step ``t``."""
        if obs is None:
            raise RequestError(f"{self.name} needs observations (run with with_obs=True)")
        with torch.inference_mode():
            x = obs.to(self._device())
            if isinstance(self.net, BCNet):
                gen = self.generator() if self.bc_action == "sample" else None
                env = self.net.act(x, self.bc_action, gen)
            elif self.deterministic:
                env = to_env(self.net.mean_action(x), self.sim_cfg)
            else:
                env = to_env(self.net.sample(x, self.generator())[0], self.sim_cfg)
        # a normal tensor (not an inference tensor): the simulator may use it under autograd
        return env.to(device=obs.ego.device, dtype=obs.ego.dtype).clone()
