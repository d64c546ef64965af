"""The small torch networks agents share, and their export as portable policy tensors."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh}


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int, activation: str = "relu",
        out_gain: float | None = None) -> nn.Sequential:
    """Linear layers with ``activation`` between them; layer ``i`` of the result is at index ``2 * i``.

    With ``out_gain`` the weights get orthogonal initialisation (sqrt(2) for hidden layers, ``out_gain``
    for the last), as policy-gradient implementations usually do.
    """
    layers: list[nn.Module] = []
    width = in_dim
    for h in hidden:
        layers += [nn.Linear(width, h), ACTIVATIONS[activation]()]
        width = h
    layers.append(nn.Linear(width, out_dim))
    if out_gain is not None:
        linears = [m for m in layers if isinstance(m, nn.Linear)]
        for i, layer in enumerate(linears):
            nn.init.orthogonal_(layer.weight, gain=out_gain if i == len(linears) - 1 else 2**0.5)
            nn.init.zeros_(layer.bias)
    return nn.Sequential(*layers)


def export_mlp(net: nn.Sequential, prefix: str) -> tuple[dict[str, np.ndarray], list[str]]:
    """The linear layers of ``net`` as numpy tensors named ``{prefix}.{i}.weight`` / ``.bias``."""
    tensors: dict[str, np.ndarray] = {}
    names: list[str] = []
    linears = [m for m in net if isinstance(m, nn.Linear)]
    for i, layer in enumerate(linears):
        name = f"{prefix}.{i}"
        tensors[f"{name}.weight"] = layer.weight.detach().cpu().numpy().copy()
        tensors[f"{name}.bias"] = layer.bias.detach().cpu().numpy().copy()
        names.append(name)
    return tensors, names


def import_mlp(net: nn.Sequential, prefix: str, tensors: dict[str, np.ndarray]) -> None:
    """Load tensors written by ``export_mlp`` back into a network of the same shape."""
    linears = [m for m in net if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for i, layer in enumerate(linears):
            layer.weight.copy_(torch.from_numpy(np.asarray(tensors[f"{prefix}.{i}.weight"])))
            layer.bias.copy_(torch.from_numpy(np.asarray(tensors[f"{prefix}.{i}.bias"])))
