"""Configuration of ``bcsac infer-actions``."""

from __future__ import annotations

from dataclasses import dataclass

from bcsac.dynamics import BicycleParams
from bcsac.errors import ConfigError

MODES = ("smooth", "per-step")
AGENT_SETS = ("ego", "vehicles")


@dataclass(frozen=True)
class InverseDynamicsConfig:
    """How expert actions are fitted. Loadable from the ``[infer_actions]`` table of a TOML file.

    The ``*_sigma_*`` fields are the expected size of each residual: a residual is divided by its
    sigma before squaring, so a smaller sigma is a stronger term.
    """

    mode: str = "smooth"
    """smooth: fit all states and actions of a track at once (corner errors, dynamics, smoothness);
    per-step: the literal one-step fit from each logged state, for comparison."""
    agents: str = "ego"
    """ego: fit the logging vehicle only; vehicles: the ego and every agent of type VEHICLE.
    Pedestrians and cyclists are never fitted with the car model."""
    wheelbase_fraction: float = BicycleParams.wheelbase_fraction
    """Wheelbase as a fraction of the box length."""
    rear_fraction: float = BicycleParams.rear_fraction
    """Rear axle to box centre, as a fraction of the wheelbase."""
    max_steer_rad: float = BicycleParams.max_steer_rad
    """Bound on the front tire angle magnitude, rad."""
    min_accel_mps2: float = BicycleParams.min_accel_mps2
    """Lower bound on acceleration, m/s^2."""
    max_accel_mps2: float = BicycleParams.max_accel_mps2
    """Upper bound on acceleration, m/s^2."""
    reverse: bool = BicycleParams.reverse
    """Fit with a bicycle that may drive backwards. False (default) fits the simulator's model,
    whose speed never goes below 0, so fitted actions replay in the simulator as fitted; set it
    for logs of reversing vehicles (their actions then do not replay in the simulator)."""
    corner_sigma_m: float = 0.05
    """Expected RMS corner error of the log (localisation or tracking noise), m."""
    speed_sigma_mps: float = 0.5
    """Expected error of the logged speed, m/s (the speed term only fixes sign and scale)."""
    jerk_sigma_mps3: float = 1.5
    """Expected size of the change of acceleration per second (smoothness prior), m/s^3."""
    steer_rate_sigma_radps: float = 0.15
    """Expected size of the change of tire angle per second (smoothness prior), rad/s."""
    steer_prior_sigma_rad: float = 0.5
    """Weak pull of the tire angle towards 0; it decides only where motion leaves it free."""
    accel_prior_sigma_mps2: float = 10.0
    """Weak pull of the acceleration towards 0."""
    dynamics_sigma: float = 1e-4
    """Allowed defect of the forward model per step (m, rad, m/s); tiny = states obey the model."""
    bound_sigma: float = 1e-3
    """Penalty scale on an action beyond its bound, before the final clip."""
    max_iterations: int = 20
    """Levenberg-Marquardt iterations at most."""
    tolerance: float = 1e-4
    """A track has converged when an accepted step lowers its cost by less than this share."""
    batch_agents: int = 64
    """Tracks solved together in one banded system; 16-128 keeps the arrays in cache (fastest)."""
    min_valid_steps: int = 10
    """Tracks with fewer valid steps are not fitted."""
    infeasible_drift_m: float = 1.0
    """A track whose open-loop replay strays farther than this from the log is flagged."""
    infeasible_residual_m: float = 0.5
    """A track whose mean one-step corner residual exceeds this is flagged."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"mode must be one of {', '.join(MODES)}, not {self.mode!r}")
        if self.agents not in AGENT_SETS:
            raise ConfigError(f"agents must be one of {', '.join(AGENT_SETS)}, not {self.agents!r}")
        if not self.min_accel_mps2 < 0.0 < self.max_accel_mps2 or self.max_steer_rad <= 0.0:
            raise ConfigError("action bounds must bracket zero")

    def bicycle(self) -> BicycleParams:
        """The bicycle model these fields describe."""
        return BicycleParams(
            wheelbase_fraction=self.wheelbase_fraction,
            rear_fraction=self.rear_fraction,
            max_steer_rad=self.max_steer_rad,
            min_accel_mps2=self.min_accel_mps2,
            max_accel_mps2=self.max_accel_mps2,
            reverse=self.reverse,
        )
