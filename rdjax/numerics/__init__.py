"""The numerical core, float64, numpy and jax only: grids and quadrature, the lam and u0
families, the backstepping kernels, the exact closed-loop simulator with its ``Controller``
protocol, the exact sampled compensator and digital backstepping.

    from rdjax.numerics import SimConfig, chebyshev_lam, gains, simulate
    lam = chebyshev_lam(6.5, SimConfig().x)
"""

from rdjax.numerics.compensator import apply_operator, observer_operator
from rdjax.numerics.digital import DigitalBackstepping
from rdjax.numerics.families import chebyshev_lam, sine_series
from rdjax.numerics.grid import Chebyshev, Grid
from rdjax.numerics.kernels import control_kernel, gains, observer_kernel
from rdjax.numerics.propagator import Feedback
from rdjax.numerics.simulate import (
    BACKSTEPPING,
    BUILTIN_CONTROLLERS,
    OPEN_LOOP,
    SAMPLED_BACKSTEPPING,
    STATE_FEEDBACK,
    Controller,
    SimConfig,
    Trajectory,
    simulate,
    simulate_batch,
    simulate_with_gains,
)

__all__ = [
    "BACKSTEPPING", "BUILTIN_CONTROLLERS", "OPEN_LOOP", "SAMPLED_BACKSTEPPING", "STATE_FEEDBACK",
    "Chebyshev", "Controller", "DigitalBackstepping", "Feedback", "Grid", "SimConfig",
    "Trajectory", "apply_operator", "chebyshev_lam", "control_kernel", "gains",
    "observer_kernel", "observer_operator", "simulate", "simulate_batch", "simulate_with_gains",
    "sine_series",
]
