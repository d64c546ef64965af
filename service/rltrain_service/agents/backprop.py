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

import numpy as np
import torch
from torch import nn

Layers = list[tuple[torch.Tensor, torch.Tensor]]


def tanh_(h: torch.Tensor) -> torch.Tensor:
    """``torch.tanh(h)``, computed in place: by numpy's vectorised kernel on a contiguous float32 CPU
    tensor, by torch otherwise. torch 2.13's CPU ``tanh`` runs one element at a time, about 3 ns each on
    these machines (24 us for a (256, 32) batch, where a matrix product of it takes 13 us); numpy's takes
    a sixth of that, and agrees with torch's (the readable reference) to float32 rounding, not bit for
    bit (``tests/test_backprop.py`` holds them to it). ``h`` must be the caller's own (a layer's fresh output)."""
    if h.device.type == "cpu" and h.dtype == torch.float32 and h.is_contiguous() and not h.requires_grad:
        values = h.numpy()
        np.tanh(values, out=values)
        return h
    return torch.tanh_(h)


def _activation(h: torch.Tensor, activation: str) -> torch.Tensor:
    return tanh_(h) if activation == "tanh" else torch.relu(h)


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
            h = _activation(h, activation)
    return h, inputs


def _activation_backward(grad: torch.Tensor, h: torch.Tensor, activation: str) -> torch.Tensor:
    """``grad`` through the activation whose output was ``h``: ``grad * (1 - h * h)`` for tanh,
    ``grad * (h > 0)`` for ReLU. ReLU's is ``threshold_backward``, the kernel autograd uses: one op
    instead of a comparison and a product, and the same numbers (zeros unsigned), 2-7x faster here
    (docs/benchmarks.md, thirteenth session). Tanh's keeps the written form: ``tanh_backward`` rounds
    differently in the last bit, which would change every tanh network's training."""
    if activation == "tanh":
        return grad * (1.0 - h * h)
    return torch.ops.aten.threshold_backward(grad, h, 0)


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
            grad = _activation_backward(grad, x, activation)


def forward_packed(layers: Layers, x: torch.Tensor, activation: str,
                   exact: bool = True) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """``forward`` for packed networks (``agents/packed.py``): S networks of one shape, each weight
    ``(S, out, in)`` and bias ``(S, out)``, on a batch ``(S, n, in)``; seed s's rows see only network s.
    The same arithmetic as S calls of ``forward``, as one batched matrix product per layer. With
    ``exact`` False, a one-output layer is batched too, and may differ from ``forward`` in the last bit
    (the update, which is not bit for bit anyway, takes that)."""
    inputs = []
    h = x
    last = len(layers) - 1
    for i, (weight, bias) in enumerate(layers):
        inputs.append(h)
        if exact and weight.shape[1] == 1:
            # One output (a critic's value, a one-dimensional action): ``addmm`` takes a matrix-vector
            # kernel here that sums in another order than the batched product; per seed, it is exact.
            h = torch.stack([torch.addmm(bias[s], h[s], weight[s].t()) for s in range(weight.shape[0])])
        else:
            h = torch.baddbmm(bias.unsqueeze(1), h, weight.transpose(1, 2))
        if i < last:
            h = _activation(h, activation)
    return h, inputs


def backward_packed(layers: Layers, inputs: list[torch.Tensor], grad_output: torch.Tensor,
                    activation: str) -> list[torch.Tensor]:
    """``backward`` for packed networks: the gradients of every weight and bias, in ``layers`` order
    (weight, bias, weight, bias, ...), each with the seed dimension first. They are returned rather than
    set as ``.grad``, for the packed optimizer to take in one flat buffer."""
    grads: list[torch.Tensor] = []
    grad = grad_output
    for i in range(len(layers) - 1, -1, -1):
        weight, _ = layers[i]
        x = inputs[i]
        grads += [grad.sum(1), grad.transpose(1, 2).bmm(x)]
        if i:
            grad = grad.bmm(weight)
            grad = _activation_backward(grad, x, activation)
    grads.reverse()
    return grads
