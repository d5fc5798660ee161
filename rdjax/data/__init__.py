"""(lam, u0) -> closed loops under backstepping -> arrays on disk: sampling
(``sampling``), sharded generation with resume (``generate``), storage and loading
(``store``), training sequences and targets (``sequences``) and excitation data
(``excitation``).

    from rdjax.data import make_dataset, load_split
    make_dataset(get_config("tiny"), seed=0, workdir="runs/tiny")
    train = load_split("runs/tiny", get_config("tiny"), "train")
"""

from rdjax.data.generate import make_dataset
from rdjax.data.sampling import initial_condition, sample_inputs, sim_config
from rdjax.data.sequences import ClosedLoopCases, Sequences, subsample
from rdjax.data.store import SPLITS, TrajectorySet, load_meta, load_split

__all__ = ["SPLITS", "ClosedLoopCases", "Sequences", "TrajectorySet", "initial_condition",
           "load_meta", "load_split", "make_dataset", "sample_inputs", "sim_config", "subsample"]
