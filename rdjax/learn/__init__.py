"""Everything that changes weights: losses, augmentation, the one optimiser factory,
sharding, supervised training, DAgger, closed-loop fine-tuning and kernel-operator training.

    from rdjax.learn import train_model
    train_model(get_config("tiny"), workdir="runs/tiny", kind="deeponet-lti", loss="mod")
"""

from rdjax.learn.dagger import dagger
from rdjax.learn.finetune import finetune
from rdjax.learn.kernel_operator import train_kernel_operator
from rdjax.learn.supervised import train_model

__all__ = ["dagger", "finetune", "train_kernel_operator", "train_model"]
