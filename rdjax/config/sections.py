"""The sections of the config tree that describe the problem and the supervised model: the
data set (``DataConfig``), the network (``ModelConfig``), its supervised training
(``TrainConfig``) and the evaluation (``EvalConfig``); every field checked at construction."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from rdjax.errors import UserError


def _positive_int(name: str, v) -> None:
    if isinstance(v, bool) or not (isinstance(v, int) and v >= 1):
        raise UserError(f"{name} must be an integer >= 1, got {v!r}")



def check_families(c, section: str) -> None:
    """The checks of the lam and u0 families that ``DataConfig`` owns and
    ``rdjax.env.EnvConfig`` shares (its fields nx, nu_min, nu_max, ic_modes, ic_norm_min,
    ic_norm_max): a one-line UserError naming ``section``."""
    if isinstance(c.ic_modes, bool) or not (isinstance(c.ic_modes, int)
                                            and 1 <= c.ic_modes < c.nx - 1):
        raise UserError(f"{section}.ic_modes must be an integer in [1, nx-2], got "
                        f"{c.ic_modes!r}")
    if c.nu_min > c.nu_max:
        raise UserError(f"{section}.nu_min={c.nu_min} exceeds {section}.nu_max={c.nu_max}")
    if not (0 < c.ic_norm_min <= c.ic_norm_max):
        raise UserError(f"{section} needs 0 < ic_norm_min <= ic_norm_max, got "
                        f"{c.ic_norm_min}, {c.ic_norm_max}")


@dataclass(frozen=True)
class DataConfig:
    """Closed-loop data set under backstepping output feedback (paper section V)."""

    n_lam: int = 1000  # distinct reaction coefficients
    n_ic: int = 10  # initial conditions per lam
    nu_min: float = 4.0
    nu_max: float = 9.0
    amplitude: float = 50.0  # lam = amplitude * cos(nu arccos x)
    lam_file: str = ""  # else: the user's own lam, a .npy of shape (n_lam, n >= 5), each row lam
    #                     at n equispaced points of [0, 1] (interpolated to nx); nu is then NaN
    nx: int = 101  # equispaced grid: lam sensors, kernels, fields
    n_cheb: int = 32  # simulator resolution
    T: float = 2.0
    dt_sample: float = 1e-3  # stored sample period of p and U
    ic_modes: int = 6  # u0 = sum_k a_k sin(k pi x), k = 1..ic_modes
    ic_decay: float = 1.5  # a_k ~ N(0,1) / k**ic_decay, scaled to ||u0|| ~ U[norm_min, norm_max]
    ic_norm_min: float = 0.5
    ic_norm_max: float = 1.5
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)  # train / val / test, by lam
    chunk_lam: int = 100  # lam per simulation chunk (bounds memory)

    def __post_init__(self):
        # the grid, resolution, horizon and period are checked by the simulator config they
        # make (rdjax.data.sampling.sim_config -> rdjax.numerics.simulate.SimConfig)
        for name in ("n_lam", "n_ic", "chunk_lam"):
            _positive_int(f"data.{name}", getattr(self, name))
        for name in ("nu_min", "nu_max", "amplitude", "ic_decay", "ic_norm_min", "ic_norm_max"):
            if not math.isfinite(getattr(self, name)):
                raise UserError(f"data.{name} must be finite, got {getattr(self, name)!r}")
        check_families(self, "data")
        if self.lam_file and not (self.lam_file.endswith(".npy")
                                  and Path(self.lam_file).is_file()):
            raise UserError(f"data.lam_file must be an existing .npy file, got "
                            f"{self.lam_file!r}")
        fr = tuple(self.split)
        if len(fr) != 3 or not all(math.isfinite(f) and f >= 0 for f in fr) or fr[0] <= 0:
            raise UserError(f"data.split must be 3 fractions >= 0 (train > 0), got {fr!r}")
        if abs(sum(fr) - 1.0) > 1e-9:
            raise UserError(f"data.split fractions must sum to 1, got {fr!r} (sum {sum(fr)})")


@dataclass(frozen=True)
class ModelConfig:
    """DeepONet-LSTM sizes (paper section IV) and the memoryless DeepONet ablation."""

    n_sensors: int = 101  # lam sensor points N_x (subsampled from the data grid)
    width: int = 208  # hidden width of branch / trunk / embedding MLPs
    depth: int = 2  # hidden layers of the branch and trunk MLPs
    m: int = 64  # DeepONet basis size
    embed_depth: int = 2  # hidden layers of the embedding MLP E (eta -> z_lam)
    d_lam: int = 32  # coefficient embedding z_lam
    lstm_hidden: int = 64  # LSTM hidden units; DeepONet-LTI: the number of complex modes
    q_width: int = 128  # output net Q hidden width
    q_depth: int = 1  # hidden layers of Q
    zero_preserving: bool = True  # p = 0 -> U = 0 exactly (rdjax.models.layers.LSTMCell);
    #                               False: the paper's unconstrained LSTM
    lti_min_decay: float = 1e-4  # DeepONet-LTI: every mode decays at least this much per
    #                              sample (|mu_k| <= exp(-lti_min_decay)); `rdjax train
    #                              --lti-min-rate` sets it in s^-1
    precise_zero: bool = True  # zero_preserving outputs Q(h) - Q(0) (LSTM) and T(p) - T(0)
    #                            (DeepONet) by MLP.delta, to float32 precision however small h;
    #                            False: two float32 evaluations subtracted, a floor near 1e-7
    #                            in U (the models trained before it; issue #24)
    lstm_min_decay: float = 0.0  # DeepONet-LSTM: the forget gate is at most exp(-this) per
    #                              sample, so no cell holds a memory slower than this rate; 0
    #                              is the paper's cell (issue #24: saturated forget gates hold
    #                              the 0.5 ms model's loop at a zero rate at nu >= 8.5)
    first_weight: float = 1.0  # the weight of the first sample p_0 (DeepONet-LTI: in its
    #                            convolution, 0.5 the trapezoid rule's for a history that
    #                            starts at t = 0; DeepONet-LSTM: p_0 enters the cell times it);
    #                            named lti_first_weight in models stored before it applied
    #                            to the LSTM (read as first_weight)
    homogeneous: bool = False  # DeepONet-LSTM: the cell reads p_j / s_j and the output is
    #                            s_j Q(h_j), s_j the signed running peak of |p| (the jumps
    #                            log(s_j / s_{j-1}) an input, the cell state rescaled with
    #                            them): U is exactly linear in the amplitude of p, as the law
    #                            (rdjax.models.networks.DeepONetLSTM)

    def __post_init__(self):
        for name in ("n_sensors", "width", "m", "d_lam", "lstm_hidden", "q_width"):
            _positive_int(f"model.{name}", getattr(self, name))
        for name in ("depth", "embed_depth", "q_depth"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 0):
                raise UserError(f"model.{name} must be a non-negative integer, got {v!r}")
        if not (isinstance(self.lti_min_decay, float) and 0.0 < self.lti_min_decay < 1.0):
            raise UserError(f"model.lti_min_decay must be a number in (0, 1) (per sample), got "
                            f"{self.lti_min_decay!r}")
        if not (isinstance(self.lstm_min_decay, float) and 0.0 <= self.lstm_min_decay < 1.0):
            raise UserError(f"model.lstm_min_decay must be a number in [0, 1) (per sample), got "
                            f"{self.lstm_min_decay!r}")
        if not (isinstance(self.first_weight, float) and 0.0 <= self.first_weight <= 1.0):
            raise UserError(f"model.first_weight must be a number in [0, 1], got "
                            f"{self.first_weight!r}")
        if self.n_sensors < 2:
            raise UserError(f"model.n_sensors must be >= 2, got {self.n_sensors}")


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 60
    batch_size: int = 64
    lr: float = 1e-3  # 2e-3 blew the paper-size LSTM up at epoch 9 (loss x100, no recovery)
    lr_final_frac: float = 0.02  # cosine decay to lr * lr_final_frac
    warmup_epochs: int = 2
    clip_norm: float = 1.0
    weight_decay: float = 0.0
    alpha: float = 5e-3  # modified loss weights (used when loss == "mod")
    beta: float = 1e-7
    stride: int = 2  # controller sample period = stride * data dt_sample
    norm_floor: float = 1.0  # time weight (rdjax.models.normaliser); 1 = the paper's plain
    hold_mean: bool = True  # targets: mean of U over each hold interval (False: U(t_j))
    lead: float = 0.0  # > 0: targets U(t_j + lead * dt) (linear interpolation of the data),
    #                    in place of hold_mean; 0.5 compensates the zero-order hold's half-sample
    #                    lag (rdjax.data.sequences.subsample)
    mix_prob: float = 0.0  # probability a training sequence is replaced by a random
    #                        combination of the sequences sharing its lam (exact: p -> U is linear)
    scale_max: float = 1.0  # > 1: each training sequence (p, U) times c, log c ~ U[-log s, log s]
    #                         (exact for the linear operator; teaches amplitude equivariance)
    excite_per_lam: int = 0  # extra disturbed closed loops per training lam (rdjax.data.excitation)
    excite_sigma: tuple[float, float] = (0.1, 3.0)  # disturbance amplitude range (units of U)
    excite_decay_max: float = 8.0  # disturbance envelope e^{-r t}, r ~ U[0, this]
    early_weight: float = 0.0  # L_U sample weights 1 + early_weight exp(-t / early_tau)
    early_tau: float = 0.02  # s
    late_rate: float = 0.0  # > 0: L_U sample weights also times min(exp(2 late_rate t), late_cap):
    #                         the tail, where U is small and the loop amplifies a misfit, counts
    late_cap: float = 1e3
    rel_weight: float = 0.5  # weigh sequences by (mean U~^2)^-rel_weight (1: relative error)
    full_every: int = 4  # every n-th optimiser step uses whole sequences, the others ...
    prefix_frac: float = 0.125  # ... their first prefix_frac of the horizon (from t = 0)
    cl_val_every: int = 5  # > 0: every this many epochs run val cases in closed loop and keep
    cl_val_cases: int = 16  # the best on that score (rdjax.eval.metrics.closed_loop_score)
    ckpt_seconds: float = 30.0  # write checkpoints at most this often (and at the end / on exit)
    seed: int = 0

    def __post_init__(self):
        for name in ("epochs", "batch_size", "stride", "full_every"):
            _positive_int(f"train.{name}", getattr(self, name))
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise UserError(f"train.lr must be a positive number, got {self.lr!r}")
        if not (math.isfinite(self.lead) and 0.0 <= self.lead <= 1.0):
            raise UserError(f"train.lead must be in [0, 1] (a fraction of the sample period), "
                            f"got {self.lead!r}")
        if not (math.isfinite(self.late_rate) and self.late_rate >= 0):
            raise UserError(f"train.late_rate must be a rate >= 0 in s^-1, got {self.late_rate!r}")
        if not (math.isfinite(self.scale_max) and self.scale_max >= 1.0):
            raise UserError(f"train.scale_max must be a number >= 1, got {self.scale_max!r}")
        if not (0 < self.norm_floor <= 1):
            raise UserError(f"train.norm_floor must be in (0, 1], got {self.norm_floor}")


@dataclass(frozen=True)
class EvalConfig:
    nus: tuple[float, ...] = (4.3, 6.5, 8.8)
    max_test: int = 1000  # cap on held-out test trajectories evaluated in closed loop
    # horizon in s of the long-horizon check on Table 1's cases (rdjax.eval.horizon: does
    # norm u keep decaying after T?); 0 skips it
    long_T: float = 30.0
    # the plant the controllers are evaluated on (rdjax.numerics.simulate.SimConfig.plant):
    # "chebyshev" (the data's own) or "fd" (finite differences on fd_nodes uniform nodes);
    # `rdjax robustness` always adds rows on the fd plant at fd_nodes
    plant: str = "chebyshev"
    fd_nodes: int = 201

    def __post_init__(self):
        if not (math.isfinite(self.long_T) and self.long_T >= 0):
            raise UserError(f"eval.long_T must be a number >= 0 (s), got {self.long_T!r}")
        if self.plant not in ("chebyshev", "fd"):
            raise UserError(f"eval.plant must be chebyshev or fd, got {self.plant!r}")
        if isinstance(self.fd_nodes, bool) or not (isinstance(self.fd_nodes, int)
                                                   and self.fd_nodes >= 5):
            raise UserError(f"eval.fd_nodes must be an integer >= 5, got {self.fd_nodes!r}")
