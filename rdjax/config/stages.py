"""The sections of the config tree for the stages that start from a trained model: closed-loop
fine-tuning (``FinetuneConfig``), DAgger (``DaggerConfig``) and the kernel operator
(``KernelOperatorConfig``); every field checked at construction."""

from __future__ import annotations

import math
from dataclasses import dataclass

from rdjax.config.sections import _positive_int
from rdjax.errors import UserError

IMIT = ("sq", "abs", "log")  # the imitation terms I(E_U) (rdjax.learn.finetune_objective)
TAIL_REF = ("total", "bs")  # what the late state energy is measured against
SELECT = ("objective", "median", "last")  # what picks the kept fine-tuning checkpoint


@dataclass(frozen=True)
class FinetuneConfig:
    """Closed-loop fine-tuning through the differentiable simulator (rdjax.learn.finetune)."""

    steps: int = 200
    batch: int = 8  # closed loops per optimiser step
    T: float | None = None  # horizon of the training closed loops in s (None: 1, or the data
    #                         horizon where that is shorter; truncation bounds cost and memory)
    lr: float = 3e-5  # 2e-4 destabilised the quick model within 20 steps (val x170)
    lr_end_frac: float = 0.05  # the cosine schedule ends at this x lr (a stage's best
    #                            validation is mostly near its end, where the step is small)
    clip_norm: float = 1.0
    w_imit: float = 1.0
    imit: str = "sq"  # I(E_U): "sq" E_U^2, "abs" E_U, "log" log10 E_U^2
    w_track: float = 0.0
    w_tail: float = 2e-3
    w_effort: float = 0.0
    w_sup: float = 0.0  # supervised (teacher-forced) term on the data stage's sequences
    detach_plant: bool = False  # the network sees stop_gradient(p): no gradient through the
    #                             plant (DAgger: teacher-forced on its own closed loop's p)
    tail_ref: str = "total"  # "total": late energy / all of backstepping's (log, unbounded
    #                          below); "bs": / backstepping's own late energy, log10(r + 1)
    tail_eps: float = 1e-14
    tail_from: float = 0.5  # the late window is [tail_from T, T]: at 0.5 its energy is that
    #                         near T/2; 0.85 (T = 2) sees the slowest closed-loop modes, which
    #                         set norm u(T) (pretrained/paper-05ms-lti-floor-finetuned)
    lr_decay_scale: float = 1.0  # the DeepONet-LTI's bank.log_decay steps at lr x this: a
    #                              log-rate, moved by ~lr per Adam step, changes a pole's decay
    #                              by the fraction lr (1500 steps at 3e-5: 4.5 % at most)
    single_mode: float = 0.0  # add this x N training cases whose u0 is one sine mode
    #                           (rdjax.learn.finetune.single_mode_cases)
    val_single_mode: float = 0.0  # the same for the validation set (a fixed seed)
    scale_max: float = 1.0  # > 1: add a copy of every training case with u0 times a factor
    #                         log-uniform in [1 / scale_max, scale_max] (rdjax.learn.finetune.
    #                         scaled_cases), and of every validation case (a fixed seed)
    nu_range: tuple[float, float] | None = None  # train on the cases with nu in [lo, hi] only
    ema: float = 0.0  # > 0: validate (and keep) the exponential moving average of the
    #                   iterates, ema <- ema x ema + (1 - ema) x net after every step, in place
    #                   of the iterate itself (0: the iterate)
    val_every: int = 25
    n_val: int = 32  # validation closed loops (at most the validation split)
    select: str = "objective"  # the checkpoint kept: the lowest validation objective, or
    #                            ("median") the lowest validation median E_U among those that
    #                            stabilise every validation loop (norm u(T) <= 1e-2), or
    #                            ("last") the final step's (the end of an anneal cycle, for
    #                            an average of cycle ends: rdjax average)
    seed: int = 0
    resume_every: int = 10  # steps between resume states (a killed run continues from one)

    def __post_init__(self):
        for name in ("steps", "batch", "val_every", "n_val", "resume_every"):
            _positive_int(f"finetune.{name}", getattr(self, name))
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise UserError(f"finetune.lr must be a positive number, got {self.lr!r}")
        if not (math.isfinite(self.lr_end_frac) and 0 <= self.lr_end_frac <= 1):
            raise UserError(f"finetune.lr_end_frac must be in [0, 1], got {self.lr_end_frac!r}")
        for name in ("w_imit", "w_track", "w_tail", "w_effort", "w_sup"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise UserError(f"finetune.{name} must be a finite number >= 0, got {v!r}")
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise UserError(f"finetune.seed must be >= 0 (an integer), got {self.seed!r}")
        if self.T is not None and not (math.isfinite(self.T) and self.T > 0):
            raise UserError(f"finetune.T must be a positive horizon in s, got {self.T!r}")
        for name in ("single_mode", "val_single_mode"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise UserError(f"finetune.{name} must be a finite number >= 0, got {v!r}")
        if self.nu_range is not None:
            lo, hi = self.nu_range
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise UserError(f"finetune.nu_range needs LO < HI, got {lo} {hi}")
        if not (math.isfinite(self.scale_max) and self.scale_max >= 1):
            raise UserError(f"finetune.scale_max must be a number >= 1, got {self.scale_max!r}")
        if not (math.isfinite(self.ema) and 0 <= self.ema < 1):
            raise UserError(f"finetune.ema must be in [0, 1), got {self.ema!r}")
        if self.imit not in IMIT:
            raise UserError(f"imit must be one of {', '.join(IMIT)}, got {self.imit!r}")
        if not (math.isfinite(self.lr_decay_scale) and self.lr_decay_scale > 0):
            raise UserError(f"lr_decay_scale must be a positive number, got "
                            f"{self.lr_decay_scale}")
        if not 0.0 <= self.tail_from < 1.0:
            raise UserError(f"tail_from must be in [0, 1), got {self.tail_from}")
        if self.select not in SELECT:
            raise UserError(f"finetune.select must be one of {', '.join(SELECT)}, got "
                            f"{self.select!r}")
        if self.tail_ref not in TAIL_REF:
            raise UserError(f"tail_ref must be one of {', '.join(TAIL_REF)}, got "
                            f"{self.tail_ref!r}")


@dataclass(frozen=True)
class KernelOperatorConfig:
    """The kernel-operator baseline lam -> (k1, g1) (rdjax.models.kernel_operator)."""

    nx: int = 101
    n_sensors: int = 101
    width: int = 128
    depth: int = 3
    m: int = 64
    epochs: int = 3000
    batch_size: int = 64
    lr: float = 1e-3
    seed: int = 0
    resume_every: int = 100  # epochs between resume states (a killed run continues from one)

    def __post_init__(self):
        for name in ("nx", "n_sensors", "width", "depth", "m", "epochs", "batch_size",
                     "resume_every"):
            _positive_int(f"kernel_op.{name}", getattr(self, name))
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise UserError(f"kernel_op.lr must be a positive number, got {self.lr!r}")


@dataclass(frozen=True)
class DaggerConfig:
    """Dataset aggregation on the network's own closed loops (rdjax.learn.dagger)."""

    rounds: int = 2
    epochs: int = 4  # training epochs per round
    lr: float = 3e-5  # peak learning rate of each round (1e-4 gave no gain on the paper model)
    cl_cases: int = 64  # validation closed loops for the selection score
    max_growth: float = 5.0  # drop rollouts with max|p| (or max|label|) beyond this x
    #                          backstepping's on the same case
    chunk: int = 250  # closed loops per jitted batch

    def __post_init__(self):
        for name in ("rounds", "epochs", "cl_cases", "chunk"):
            _positive_int(f"dagger.{name}", getattr(self, name))
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise UserError(f"dagger.lr must be a positive number, got {self.lr!r}")
        if not (math.isfinite(self.max_growth) and self.max_growth > 0):
            raise UserError(f"dagger.max_growth must be a positive number, got "
                            f"{self.max_growth!r}")
