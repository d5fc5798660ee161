"""Frozen, typed configuration trees with named presets (``quick``, ``paper``).

The resolved config is written beside every artefact (data set, checkpoint, metrics) as JSON
and checked by whatever reads the artefact back (see ``check_matches``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from rdjax.errors import UserError


@dataclass(frozen=True)
class DataConfig:
    """Closed-loop data set under backstepping output feedback (paper section V)."""

    n_lam: int = 1000  # distinct reaction coefficients
    n_ic: int = 10  # initial conditions per lam
    nu_min: float = 4.0
    nu_max: float = 9.0
    amplitude: float = 50.0  # lam = amplitude * cos(nu arccos x)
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
    zero_preserving: bool = True  # p = 0 -> U = 0 exactly (rdjax.model.LSTMCell); False: the
    #                               paper's unconstrained LSTM
    lti_min_decay: float = 1e-4  # DeepONet-LTI: every mode decays at least this much per
    #                              sample (|mu_k| <= exp(-lti_min_decay)); `rdjax train
    #                              --lti-min-rate` sets it in s^-1
    lti_first_weight: float = 1.0  # DeepONet-LTI: the weight of the first sample p_0 in its
    #                                convolution; 0.5 is the trapezoid rule's for a history
    #                                that starts at t = 0 (rdjax.model.DeepONetLTI)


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
    norm_floor: float = 1.0  # time weight of the normaliser (rdjax.train); 1 = paper's plain
    hold_mean: bool = True  # targets: mean of U over each hold interval (False: U(t_j))
    lead: float = 0.0  # > 0: targets U(t_j + lead * dt) (linear interpolation of the data),
    #                    in place of hold_mean; 0.5 compensates the zero-order hold's half-sample
    #                    lag (rdjax.train.subsample)
    mix_prob: float = 0.0  # probability a training sequence is replaced by a random
    #                        combination of the sequences sharing its lam (exact: p -> U is linear)
    scale_max: float = 1.0  # > 1: each training sequence (p, U) times c, log c ~ U[-log s, log s]
    #                         (exact for the linear operator; teaches amplitude equivariance)
    excite_per_lam: int = 0  # extra disturbed closed loops per training lam (rdjax.train)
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
    cl_val_cases: int = 16  # the best on that score (rdjax.train.closed_loop_score)
    ckpt_seconds: float = 30.0  # write checkpoints at most this often (and at the end / on exit)
    seed: int = 0


@dataclass(frozen=True)
class EvalConfig:
    nus: tuple[float, ...] = (4.3, 6.5, 8.8)
    max_test: int = 1000  # cap on held-out test trajectories evaluated in closed loop


@dataclass(frozen=True)
class Config:
    name: str = "paper"
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


PRESETS: dict[str, Config] = {
    "paper": Config(name="paper"),
    # the paper's data and network with the controller at the data rate (1 ms, 2000 samples):
    # half the zero-order-hold floor of the 2 ms "paper" controller, at twice the training cost
    "paper-1ms": Config(name="paper-1ms", train=TrainConfig(stride=1)),
    # data and controller at 0.5 ms (4000 samples): the exact law sampled and held at 0.5 ms
    # is E_U 6.8e-3 / E_u 9.1e-3 from the continuous law at nu = 6.5, under the 1e-2 targets
    # that the 1 ms hold alone (1.39e-2 / 1.91e-2) already misses; twice the 1 ms cost
    "paper-05ms": Config(name="paper-05ms", data=DataConfig(dt_sample=5e-4),
                         train=TrainConfig(stride=1)),
    "quick": Config(
        name="quick",
        data=DataConfig(n_lam=100, n_ic=4, chunk_lam=50),
        model=ModelConfig(width=64, m=32, d_lam=16, lstm_hidden=64, q_width=64),
        train=TrainConfig(epochs=200, batch_size=16, lr=3e-3, warmup_epochs=5, cl_val_every=10),
        eval=EvalConfig(max_test=40),
    ),
    # a few seconds end to end: for tests and smoke runs
    "tiny": Config(
        name="tiny",
        data=DataConfig(n_lam=10, n_ic=2, chunk_lam=5, T=0.5, dt_sample=1e-3),
        model=ModelConfig(n_sensors=21, width=16, m=8, d_lam=4, lstm_hidden=16, q_width=16,
                          q_depth=1),
        # full_every=1: one compiled step shape (the prefix steps are tested on their own)
        train=TrainConfig(epochs=3, batch_size=4, stride=10, cl_val_every=0, full_every=1),
        eval=EvalConfig(max_test=2),
    ),
}


def config_help() -> str:
    """The --config help text of every command."""
    return "config preset: " + ", ".join(
        f"{n} (default)" if n == "quick" else n for n in sorted(PRESETS))


def add_run_args(parser, *, workdir: bool = True) -> None:
    """The --config (and --workdir) options every stage command shares."""
    parser.add_argument("--config", default="quick", help=config_help())
    if workdir:
        parser.add_argument("--workdir", default=None, help="run folder (default runs/<config>)")


def get_config(name: str) -> Config:
    try:
        return PRESETS[name]
    except KeyError:
        raise UserError(f"unknown config {name!r}; choose one of {sorted(PRESETS)}") from None


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def _from(cls, d: dict):
    kw = {}
    for f in dataclasses.fields(cls):
        if f.name not in d:
            continue
        v = d[f.name]
        if dataclasses.is_dataclass(f.type if isinstance(f.type, type) else None):
            v = _from(f.type, v)
        kw[f.name] = v
    return cls(**kw)


def from_dict(d: dict) -> Config:
    sub = {"data": DataConfig, "model": ModelConfig, "train": TrainConfig, "eval": EvalConfig}
    kw = {k: v for k, v in d.items() if k not in sub}
    for k, cls in sub.items():
        if k in d:
            vals = {kk: tuple(vv) if isinstance(vv, list) else vv for kk, vv in d[k].items()}
            kw[k] = cls(**vals)
    return Config(**kw)


def replace(cfg, **changes):
    return dataclasses.replace(cfg, **changes)


def check_matches(stored: dict, expected: dict, *, what: str, keys: tuple[str, ...] | None = None):
    """Raise UserError naming the first field where a stored artefact's config differs."""
    names = keys if keys is not None else tuple(sorted(set(stored) | set(expected)))
    for k in names:
        a, b = stored.get(k), expected.get(k)
        if isinstance(a, list):
            a = tuple(a)
        if isinstance(b, list):
            b = tuple(b)
        if a != b:
            raise UserError(
                f"{what} was made with {k}={a!r} but the config asks for {k}={b!r}; "
                f"regenerate it or use the matching config"
            )
