"""Spiral convolution, sparse pooling and the ConcatSquash-conditioned spiral block.

All layers here work in **vertex-major** layout: features are ``[N, B, C]`` (vertices, batch,
channels). Spiral gathers then copy whole ``B*C`` rows and pooling is a single sparse matmul on
``[N, B*C]`` with no transposes. :class:`animateme.nn.Denoiser` converts from/to the public
``[B, N, 3]`` layout once at its input and output.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn


def scipy_to_torch_csr(m, dtype=torch.float32) -> torch.Tensor:
    """scipy.sparse matrix [R, C] -> torch sparse CSR tensor [R, C]."""
    import scipy.sparse as sp

    import warnings

    m = sp.csr_matrix(m)
    m.sort_indices()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*[Ss]parse.*")
        return torch.sparse_csr_tensor(
            torch.from_numpy(np.asarray(m.indptr, dtype=np.int64)),
            torch.from_numpy(np.asarray(m.indices, dtype=np.int64)),
            torch.from_numpy(np.asarray(m.data, dtype=np.float32)).to(dtype),
            size=m.shape, check_invariants=False,
        )


class _SparseMM(torch.autograd.Function):
    """y = A @ x for a constant sparse CSR ``A`` [R, C] and dense ``x`` [C, F]; dx = A^T @ dy."""

    @staticmethod
    def forward(ctx, a, at, x):  # noqa: D401
        ctx.at = at
        return torch.sparse.mm(a, x)

    @staticmethod
    def backward(ctx, gy):
        return None, None, torch.sparse.mm(ctx.at, gy.contiguous())


def sparse_pool(a: torch.Tensor, at: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Pool vertex-major features ``x`` [N_in, B, C] with sparse ``a`` [N_out, N_in] -> [N_out, B, C].

    One sparse matmul over the whole batch (``[N_in, B*C]`` view); ``at`` is ``a`` transposed (CSR),
    used by the backward pass.
    """
    n, b, c = x.shape
    y = _SparseMM.apply(a, at, x.reshape(n, b * c))
    return y.view(a.shape[0], b, c)


class SpiralConv(nn.Module):
    """Spiral convolution (SpiralNet++): ``y[v] = W · concat(x[s_v,0], ..., x[s_v,L-1]) + b``.

    ``indices``: int64 [N, L] spiral of every vertex (``indices[:, 0]`` is the vertex itself).
    Input ``x`` [N, B, in_ch] (vertex-major), output [N, B, out_ch].

    Two mathematically identical evaluation orders are used (picked by channel counts):
    ``gather`` (gather neighbours, one matmul — cheaper when in_ch <= out_ch) and ``transform``
    (project every vertex with the L weight slices in one batched matmul, then gather and sum —
    cheaper when out_ch < in_ch). Both are fully vectorised over vertices and batch.
    """

    def __init__(self, in_ch: int, out_ch: int, indices, bias: bool = True, mode: str = "auto"):
        super().__init__()
        idx = torch.as_tensor(np.asarray(indices), dtype=torch.long)
        if idx.dim() != 2:
            raise ValueError(f"spiral indices: expected [N, L], found shape {tuple(idx.shape)}")
        self.in_ch, self.out_ch = int(in_ch), int(out_ch)
        self.num_vertices, self.length = int(idx.shape[0]), int(idx.shape[1])
        # one contiguous index column per spiral slot: [L, N]
        self.register_buffer("indices", idx.t().contiguous(), persistent=False)
        self.weight = nn.Parameter(torch.empty(self.length * self.in_ch, self.out_ch))
        self.bias = nn.Parameter(torch.zeros(self.out_ch)) if bias else None
        if mode == "auto":
            mode = "transform" if self.out_ch <= 1.5 * self.in_ch else "gather"
        if mode not in ("gather", "transform"):
            raise ValueError(f"SpiralConv mode: expected gather|transform|auto, found {mode!r}")
        self.mode = mode
        self.reset_parameters()

    def reset_parameters(self) -> None:
        fan_in = self.length * self.in_ch
        bound = 1.0 / math.sqrt(fan_in)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [N, B, in_ch] -> [N, B, out_ch]. A loop over the L spiral slots (not over samples):
        per slot one row gather of whole [B*C] rows and one matmul, accumulated in place — faster
        on CPU than materialising the [N, B, L*C] gather and permuting it (docs/NOTES.md)."""
        return self._conv(x, self.weight.view(self.length, self.in_ch, self.out_ch), self.bias, self.mode)

    def forward_channels(self, x: torch.Tensor, start: int, bias: bool = True) -> torch.Tensor:
        """The conv of the input channels ``start : start + x.shape[2]`` alone (the others taken as 0),
        x [N, B, C'] -> [N, B, out_ch]. The conv is linear in its input, so the conv of a channel
        concatenation is the sum of the parts (each with the bias at most once): a constant part
        can be computed once and reused. The evaluation order is picked for these channels."""
        c = x.shape[2]
        w = self.weight.view(self.length, self.in_ch, self.out_ch)[:, start:start + c]
        mode = "transform" if self.out_ch <= 1.5 * c else "gather"
        return self._conv(x, w, self.bias if bias else None, mode)

    def _conv(self, x: torch.Tensor, w: torch.Tensor, bias: torch.Tensor | None, mode: str) -> torch.Tensor:
        n, b, c = x.shape
        L, o = self.length, self.out_ch
        cols = self.indices
        out = None
        if mode == "gather":
            x2 = x.reshape(n, b * c)
            for l in range(L):
                g = x2.index_select(0, cols[l]).view(n * b, c)
                out = g @ w[l] if out is None else torch.addmm(out, g, w[l])
        else:
            x2 = x.reshape(n * b, c)
            for l in range(L):
                y = (x2 @ w[l]).view(n, b * o).index_select(0, cols[l])
                out = y if out is None else out + y
        y = out.view(n, b, o)
        if bias is not None:
            y = y + bias
        return y

    def extra_repr(self) -> str:
        return f"{self.in_ch}, {self.out_ch}, vertices={self.num_vertices}, length={self.length}, mode={self.mode}"


class ConditionedSpiralBlock(nn.Module):
    """ConcatSquash-conditioned spiral conv (Luo & Hu 2021):

    ``h = act( SpiralConv(x) * sigmoid(W_g c + b_g) + W_b c )``

    ``x`` [N, B, in_ch] (vertex-major), ``c`` [B, cond_dim] -> [N, B, out_ch]. The gate and bias
    are per sample and per channel, broadcast over vertices.
    """

    def __init__(self, in_ch: int, out_ch: int, indices, cond_dim: int, act: str = "silu",
                 activation: bool = True):
        super().__init__()
        self.conv = SpiralConv(in_ch, out_ch, indices)
        self.gate = nn.Linear(cond_dim, out_ch)
        self.hyper_bias = nn.Linear(cond_dim, out_ch, bias=False)
        self.act = _activation(act) if activation else nn.Identity()

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        h = self.conv(x)
        g = torch.sigmoid(self.gate(c))  # [B, O]
        bb = self.hyper_bias(c)  # [B, O]
        return self.act(torch.addcmul(bb, h, g))


def _activation(name: str) -> nn.Module:
    name = name.lower()
    if name == "silu":
        return nn.SiLU()
    if name == "elu":
        return nn.ELU()
    if name in ("lrelu", "leaky_relu"):
        return nn.LeakyReLU(0.2)
    raise ValueError(f"activation: expected silu|elu|lrelu, found {name!r}")


__all__ = ["SpiralConv", "ConditionedSpiralBlock", "sparse_pool", "scipy_to_torch_csr"]
