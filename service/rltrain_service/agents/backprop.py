"""Hand-written forward and backward passes for the small MLPs of the actor-critic agents.

At CartPole's size (4 inputs, two hidden layers of 64, minibatches of 256) torch's per-operation
overhead, not arithmetic, sets the speed: autograd's graph, ``nn.Module`` dispatch and ``Distribution``
objects cost about 1.5 ms per PPO minibatch step on one core, and most of it is bookkeeping. The chain
rule through a stack of linear layers and tanh/ReLU is short to write out; doing so runs the same
arithmetic in a fraction of the time. ``tests/test_backprop.py`` checks every gradient here against
autograd.

A network is a list of ``(weight, bias)`` pairs taken from an ``nn.Sequential`` of ``nn.Linear`` layers
(``weight`` is ``(out, in)``, as torch stores it). ``forward`` keeps the input of every layer;
``backward`` turns the gradient of the loss with respect to the output into ``.grad`` of every weight
and bias, ready for a torch optimizer. Both run under ``torch.no_grad()`` (the caller's: entering it on
every call would cost more than a small layer).
"""

from __future__ import annotations

import torch
from torch import nn

Layers = list[tuple[torch.Tensor, torch.Tensor]]


def linear_layers(net: nn.Sequential) -> Layers:
    """The ``(weight, bias)`` parameters of each linear layer of ``net``, first to last."""
    return [(m.weight, m.bias) for m in net if isinstance(m, nn.Linear)]


def forward(layers: Layers, x: torch.Tensor, activation: str) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """The network's output for a batch, and the input each layer saw (what ``backward`` needs)."""
    inputs = []
    h = x
    last = len(layers) - 1
    for i, (weight, bias) in enumerate(layers):
        inputs.append(h)
        h = torch.addmm(bias, h, weight.t())
        if i < last:
            h = torch.tanh(h) if activation == "tanh" else torch.relu(h)
    return h, inputs


def backward(layers: Layers, inputs: list[torch.Tensor], grad_output: torch.Tensor, activation: str) -> None:
    """Set ``.grad`` of every weight and bias from d(loss)/d(output) of a ``forward`` pass.

    Going back through layer i: dW = g^T x_i, db = sum(g), and the gradient flowing to the layer below
    is (g W) times the derivative of its activation, written in terms of that activation's output h:
    1 - h^2 for tanh, [h > 0] for ReLU.
    """
    grad = grad_output
    for i in range(len(layers) - 1, -1, -1):
        weight, bias = layers[i]
        x = inputs[i]
        weight.grad = grad.t().mm(x)
        bias.grad = grad.sum(0)
        if i:
            grad = grad.mm(weight)
            grad = grad * (1.0 - x * x) if activation == "tanh" else grad * (x > 0)
