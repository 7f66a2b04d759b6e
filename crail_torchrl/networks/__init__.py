"""Approximators: torchrl's MLP and the normalized RBF network, with the paper's presets."""
from crail_torchrl.networks.presets import PRESETS, ROLES, ApproximatorSpec, make_approximator
from crail_torchrl.networks.rbf import NormalizedRBF

__all__ = ["PRESETS", "ROLES", "ApproximatorSpec", "NormalizedRBF", "make_approximator"]
