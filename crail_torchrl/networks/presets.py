"""The paper's approximators by name (Table 2 and Table 3)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from torch import nn
from torchrl.modules import MLP

from crail_torchrl.networks.rbf import NormalizedRBF

__all__ = ["ROLES", "PRESETS", "ApproximatorSpec", "make_approximator"]

ROLES = ("V", "Q", "pi")


@dataclass(frozen=True)
class ApproximatorSpec:
    """One approximator: ``kind`` is ``"mlp"`` (hidden sizes in ``cells``)
    or ``"rbf"`` (``cells == (num_bases,)``)."""

    kind: str
    cells: tuple[int, ...]

    def build(self, in_features: int, out_features: int, **kwargs: Any) -> nn.Module:
        if self.kind == "mlp":
            # ReLU hidden layers, linear output (section 4.1).
            return MLP(
                in_features=in_features,
                out_features=out_features,
                num_cells=list(self.cells),
                activation_class=nn.ReLU,
                **kwargs,
            )
        if self.kind == "rbf":
            (num_bases,) = self.cells
            return NormalizedRBF(in_features, out_features, num_bases, **kwargs)
        raise ValueError(f"Unknown approximator kind {self.kind!r}; valid kinds: ['mlp', 'rbf'].")


_NN_V = ApproximatorSpec("mlp", (64, 64))
PRESETS: dict[str, dict[str, ApproximatorSpec]] = {
    # Table 2
    "NN": {"V": _NN_V, "Q": ApproximatorSpec("mlp", (400, 300)), "pi": ApproximatorSpec("mlp", (400, 300))},
    "RBF": {"V": ApproximatorSpec("rbf", (64,)), "Q": ApproximatorSpec("rbf", (64,)), "pi": ApproximatorSpec("rbf", (64,))},
    # Table 3 (REINFORCE modules: no Q; we give them the NN Q for completeness)
    "BASE": {"V": _NN_V, "Q": ApproximatorSpec("mlp", (400, 300)), "pi": ApproximatorSpec("mlp", (64, 64))},
    "WIDE": {"V": _NN_V, "Q": ApproximatorSpec("mlp", (400, 300)), "pi": ApproximatorSpec("mlp", (400, 300))},
    "DEEP": {"V": _NN_V, "Q": ApproximatorSpec("mlp", (400, 300)), "pi": ApproximatorSpec("mlp", (100, 50, 25))},
    # torchrl's SAC recipe (sota-implementations/sac): 256 x 256 everywhere
    "NN256": {r: ApproximatorSpec("mlp", (256, 256)) for r in ROLES},
}


def make_approximator(preset: str | ApproximatorSpec, role: str, in_features: int, out_features: int, **kwargs: Any) -> nn.Module:
    """Builds the approximator of ``preset`` for ``role``.

    Args:
        preset (str or ApproximatorSpec): ``"NN"``, ``"RBF"`` (Table 2),
            ``"BASE"``, ``"WIDE"``, ``"DEEP"`` (Table 3), or a spec of your own.
        role (str): ``"V"``, ``"Q"`` or ``"pi"``.
        in_features (int): input size (for ``Q``: observation plus action).
        out_features (int): output size.
        **kwargs: passed to ``MLP`` or ``NormalizedRBF``.

    Examples:
        >>> from crail_torchrl.networks import make_approximator
        >>> q = make_approximator("NN", "Q", 17 + 6, 1)
        >>> [m.out_features for m in q if hasattr(m, "out_features")]
        [400, 300, 1]
    """
    if isinstance(preset, ApproximatorSpec):
        spec = preset
    else:
        if preset not in PRESETS:
            raise ValueError(f"Unknown approximator preset {preset!r}; valid presets: {list(PRESETS)}.")
        if role not in ROLES:
            raise ValueError(f"Unknown role {role!r}; valid roles: {list(ROLES)}.")
        spec = PRESETS[preset][role]
    return spec.build(in_features, out_features, **kwargs)
