"""The networks, float32 (Flax NNX): layers, the DeepONet-LSTM, the memoryless DeepONet
ablation, the DeepONet-LTI, the kernel operator, the normaliser, the one checkpoint format and
the controller adapter.

    from rdjax.models import load_neural_controller
    ctrl = load_neural_controller("pretrained/paper-05ms-lti-floor-finetuned")
    # ctrl.controller, ctrl.params go to rdjax.numerics.simulate(..., controller=, params=)
"""

from rdjax.models.checkpoint import find_checkpoint_root, load_trained
from rdjax.models.controller import (
    LoadedController,
    NeuralController,
    load_neural_controller,
    neural_controller,
    predict,
)
from rdjax.models.networks import DeepONet, DeepONetLSTM, DeepONetLTI
from rdjax.models.normaliser import Normaliser, fit_normaliser
from rdjax.models.registry import LossKind, ModelKind, build_model, init_params, param_counts

__all__ = ["DeepONet", "DeepONetLSTM", "DeepONetLTI", "LoadedController", "LossKind",
           "ModelKind", "NeuralController", "Normaliser", "build_model", "find_checkpoint_root",
           "fit_normaliser", "init_params", "load_neural_controller", "load_trained",
           "neural_controller", "param_counts", "predict"]
