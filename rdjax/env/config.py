"""The environment's settings: one frozen dataclass, checked when it is made.

The defaults are the data set's (``rdjax.config.DataConfig``): lam = 50 cos(nu arccos x),
nu ~ U[4, 9]; u0 = sum_{k<=6} a_k sin(k pi x), a_k ~ N(0, 1) / k**1.5 scaled to
||u0|| ~ U[0.5, 1.5]; T = 2 s; the control period is 1 ms.  Every bad value is a one-line
``rdjax.errors.UserError`` naming the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from rdjax.config import DataConfig, check_families
from rdjax.errors import UserError
from rdjax.numerics.kernels import DEFAULT_KERNEL, KernelConfig
from rdjax.numerics.simulate import SimConfig


def _finite(name: str, v) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise UserError(f"env.{name} must be a finite number, got {v!r}")


@dataclass(frozen=True)
class EnvConfig:
    """Static settings of ``rdjax.env.Environment`` (hashable: a static argument of jit).

    Plant: ``nx`` equispaced points on which lam and u0 are given, ``n_cheb`` Chebyshev
    intervals (the simulator's collocation, the observer's always), ``plant`` = "chebyshev"
    (the same collocation) or "fd" (finite differences on ``n_fd`` uniform nodes), horizon
    ``T`` and control period ``dt``: the action U is held over each period (zero-order hold)
    and p = u_x(0) is sampled at its start.  An episode has T / dt steps.

    Observation (a flat float64 vector, in this order): p_k, p_{k-1}, ..., p_{k-history}
    (zeros before t = 0); lam on the nx grid if ``observe_lam``; U_bs, the backstepping law on
    the observer state at t_k (the on-policy imitation label), if ``observe_backstepping``;
    t_k / T if ``observe_time``.

    Reward of the step k -> k+1, with n0 = ||u0|| (L2 on [0, 1]):
        (||u(t_k)|| - ||u(t_{k+1})||) / n0  -  effort_weight * dt * (U_k / n0)**2
    plus ``terminal_bonus`` on the last step if ||u(T)|| <= success_ratio * n0.  The episode
    terminates early (no bonus) if ||u|| exceeds ``blowup_ratio * n0`` or is not finite, and
    is truncated at t = T.  The action is clipped to [-u_max, u_max].
    """

    nx: int = 101
    n_cheb: int = 32
    plant: str = "chebyshev"  # the plant's discretisation: "chebyshev" or "fd" (see SimConfig)
    n_fd: int = 201  # nodes of the "fd" plant
    T: float = 2.0
    dt: float = 1e-3
    kernel: KernelConfig = field(default_factory=lambda: DEFAULT_KERNEL)
    # families of lam and u0 drawn by reset when none is given: the data set's
    # (rdjax.config.DataConfig owns their defaults and checks)
    nu_min: float = DataConfig.nu_min
    nu_max: float = DataConfig.nu_max
    amplitude: float = DataConfig.amplitude
    ic_modes: int = DataConfig.ic_modes
    ic_decay: float = DataConfig.ic_decay
    ic_norm_min: float = DataConfig.ic_norm_min
    ic_norm_max: float = DataConfig.ic_norm_max
    # observation
    history: int = 0
    observe_lam: bool = False
    observe_backstepping: bool = False
    observe_time: bool = False
    # action and reward
    u_max: float = 100.0
    effort_weight: float = 0.0
    terminal_bonus: float = 0.0
    success_ratio: float = 0.1
    blowup_ratio: float = 100.0

    def __post_init__(self):
        for name in ("nx", "n_cheb", "n_fd", "ic_modes", "history"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise UserError(f"env.{name} must be an integer, got {v!r}")
        for name in ("T", "dt", "nu_min", "nu_max", "amplitude", "ic_decay", "ic_norm_min",
                     "ic_norm_max", "u_max", "effort_weight", "terminal_bonus", "success_ratio",
                     "blowup_ratio"):
            _finite(name, getattr(self, name))
        for name in ("observe_lam", "observe_backstepping", "observe_time"):
            if not isinstance(getattr(self, name), bool):
                raise UserError(f"env.{name} must be true or false, got {getattr(self, name)!r}")
        if not isinstance(self.kernel, KernelConfig):
            raise UserError(f"env.kernel must be a KernelConfig, got {self.kernel!r}")
        if self.history < 0:
            raise UserError(f"env.history must be >= 0 (past samples of p), got {self.history}")
        check_families(self, "env")
        for name in ("u_max", "success_ratio", "blowup_ratio"):
            if getattr(self, name) <= 0:
                raise UserError(f"env.{name} must be positive, got {getattr(self, name)}")
        for name in ("effort_weight", "terminal_bonus"):
            if getattr(self, name) < 0:
                raise UserError(f"env.{name} must be >= 0, got {getattr(self, name)}")
        try:
            _ = self.sim
        except ValueError as e:  # the grid, resolution, horizon and period
            raise UserError(f"env: {e}") from None

    @property
    def sim(self) -> SimConfig:
        """The simulator config of the same plant: its sample period is the control period."""
        return SimConfig(nx=self.nx, n_cheb=self.n_cheb, T=float(self.T),
                         dt_sample=float(self.dt), kernel=self.kernel, plant=self.plant,
                         n_fd=self.n_fd)

    @property
    def n_steps(self) -> int:
        """Steps in an episode (T / dt)."""
        return self.sim.n_samples

    @property
    def obs_size(self) -> int:
        return (self.history + 1 + (self.nx if self.observe_lam else 0)
                + int(self.observe_backstepping) + int(self.observe_time))

    def obs_slices(self) -> dict[str, slice]:
        """Where each part of the observation lies: "p" (current first, then the history),
        and "lam", "U_bs", "t" where observed."""
        out, i = {"p": slice(0, self.history + 1)}, self.history + 1
        for name, on, n in (("lam", self.observe_lam, self.nx),
                            ("U_bs", self.observe_backstepping, 1),
                            ("t", self.observe_time, 1)):
            if on:
                out[name] = slice(i, i + n)
                i += n
        return out
