"""Approximators: torchrl's MLP and the normalized RBF network, with the paper's presets."""
from crail_torchrl.networks.presets import PRESETS, ROLES, ApproximatorSpec, make_approximator
from crail_torchrl.networks.rbf import (
    DEFAULT_INPUT_QUANTILE,
    INPUT_FIT_METHODS,
    RBF_LR,
    NormalizedRBF,
    fit_rbf_inputs,
    input_statistics,
)

__all__ = [
    "DEFAULT_INPUT_QUANTILE",
    "INPUT_FIT_METHODS",
    "PRESETS",
    "RBF_LR",
    "ROLES",
    "ApproximatorSpec",
    "NormalizedRBF",
    "fit_rbf_inputs",
    "input_statistics",
    "make_approximator",
]
