"""GTrXL's GRU-type gating layer (Parisotto et al., 2019), used in place of a residual sum.

g(x, y): r = s(W_r y + U_r x), z = s(W_z y + U_z x - b_g), h = tanh(W_g y + U_g (r * x)),
out = (1 - z) * x + z * h. With b_g > 0 (default 2) the update gate starts near 0, so each
layer starts close to the identity map: what lets GTrXL train stably.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class GRUGate(nn.Module):
    def __init__(self, d_model: int, bias: float = 2.0):
        super().__init__()
        self.w = nn.Linear(d_model, 3 * d_model, bias=False)   # W_r, W_z, W_g applied to the sublayer output y
        self.u = nn.Linear(d_model, 2 * d_model, bias=False)   # U_r, U_z applied to the stream x
        self.u_g = nn.Linear(d_model, d_model, bias=False)     # U_g applied to r * x
        self.bias = nn.Parameter(torch.full((d_model,), float(bias)))

    def update_gate(self, x: Tensor, y: Tensor) -> Tensor:
        _, wz, _ = self.w(y).chunk(3, dim=-1)
        _, uz = self.u(x).chunk(2, dim=-1)
        return torch.sigmoid(wz + uz - self.bias)

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        wr, wz, wg = self.w(y).chunk(3, dim=-1)
        ur, uz = self.u(x).chunk(2, dim=-1)
        r = torch.sigmoid(wr + ur)
        z = torch.sigmoid(wz + uz - self.bias)
        h = torch.tanh(wg + self.u_g(r * x))
        return (1 - z) * x + z * h
