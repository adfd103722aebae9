"""A plain MLP with hand-written forward-mode (tangent) and reverse (input-gradient) passes."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


class MLP(nn.Module):
    """Fully connected network with a smooth activation on every hidden layer.

    ``input_gain`` and ``input_offset`` (n_in,), if given, normalize the input first:
    the first layer sees ``input_gain * x + input_offset``. They are constants (buffers
    that the configuration rebuilds), not trained.
    """

    def __init__(self, n_in: int, hidden: tuple[int, ...], n_out: int, activation: str,
                 input_gain: torch.Tensor | None = None,
                 input_offset: torch.Tensor | None = None):
        super().__init__()
        widths = [n_in, *hidden, n_out]
        pairs = zip(widths[:-1], widths[1:], strict=True)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in pairs)
        self.activation = activation
        self.normalized = input_gain is not None
        gain = torch.ones(n_in) if input_gain is None else input_gain.float()
        offset = torch.zeros(n_in) if input_offset is None else input_offset.float()
        self.register_buffer("input_gain", gain, persistent=False)
        self.register_buffer("input_offset", offset, persistent=False)

    def _normalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.input_gain + self.input_offset if self.normalized else x

    def folded_layers(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(W, b) per layer in float64, the input normalization folded into the first:
        the plain MLP of these layers computes the same function of the raw input."""
        layers = [(layer.weight.detach().double().clone(), layer.bias.detach().double().clone())
                  for layer in self.layers]
        if self.normalized:
            w, b = layers[0]
            gain, offset = self.input_gain.double(), self.input_offset.double()
            layers[0] = (w * gain, b + w @ offset)
        return layers

    def _act(self, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Activation and its derivative at ``a``."""
        if self.activation == "tanh":
            z = torch.tanh(a)
            return z, 1.0 - z * z
        return F.softplus(a), torch.sigmoid(a)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        act = torch.tanh if self.activation == "tanh" else F.softplus
        x = self._normalize(x)
        for layer in self.layers[:-1]:
            x = act(layer(x))
        return self.layers[-1](x)

    def forward_tangent(
        self, x: torch.Tensor, dx: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
        """Output, its directional derivative along ``dx`` (one forward-mode pass), and
        the activation derivatives that ``input_gradient`` reuses."""
        slopes = []
        if self.normalized:
            x, dx = self._normalize(x), dx * self.input_gain
        for layer in self.layers[:-1]:
            x, slope = self._act(layer(x))
            dx = slope * F.linear(dx, layer.weight)
            slopes.append(slope)
        last = self.layers[-1]
        return last(x), F.linear(dx, last.weight), slopes

    def input_gradient(
        self, slopes: list[torch.Tensor], out_bar: torch.Tensor, rows: int | None = None
    ) -> torch.Tensor:
        """Vector-Jacobian product: d(out_bar . out)/dx, one reverse pass.

        ``rows`` limits the output layer to its first rows (the outputs ``out_bar`` has).
        """
        w = self.layers[-1].weight if rows is None else self.layers[-1].weight[:rows]
        z_bar = out_bar @ w
        for layer, slope in zip(reversed(self.layers[:-1]), reversed(slopes), strict=True):
            z_bar = (z_bar * slope) @ layer.weight
        return z_bar * self.input_gain if self.normalized else z_bar
