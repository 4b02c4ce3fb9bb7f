"""Spiral convolution, sparse pooling and the ConcatSquash-conditioned spiral block.

All layers here work in **vertex-major** layout: features are ``[N, B, C]`` (vertices, batch,
channels). Spiral gathers then copy whole ``B*C`` rows and pooling is a single sparse matmul on
``[N, B*C]`` with no transposes. :class:`animateme.nn.Denoiser` converts from/to the public
``[B, N, 3]`` layout once at its input and output.
"""
from __future__ import annotations

import contextlib
import math
import threading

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


#: the weight gradients' products contract over all N*B rows with small outer sizes; split into
#: this many chunks (one bmm, then a sum) they run 1.3-1.8x faster on CPU (docs/NOTES.md, session 8)
WGRAD_CHUNKS = 8


def _tn(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a.t() @ b`` for a [K, M], b [K, P] (contiguous) with K large and M, P small: the K rows in
    ``WGRAD_CHUNKS`` chunks, one batched matmul, summed (the same sums in another order)."""
    k = a.shape[0]
    ch = WGRAD_CHUNKS
    if k < 64 * ch or k % ch:
        return a.t() @ b
    return torch.bmm(a.view(ch, k // ch, -1).transpose(1, 2), b.view(ch, k // ch, -1)).sum(0)


def _nn(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for a [M, K], b [K, P] (contiguous) with K large and M, P small (as :func:`_tn`)."""
    m, k = a.shape
    ch = WGRAD_CHUNKS
    if k < 64 * ch or k % ch:
        return a @ b
    return torch.bmm(a.view(m, ch, k // ch).transpose(0, 1), b.view(ch, k // ch, -1)).sum(0)


def _auto_mode(c: int, o: int) -> str:
    """The cheaper evaluation order for ``c`` inputs and ``o`` outputs: "transform" (project, then
    gather) unless the outputs are over 1.5x the inputs."""
    return "transform" if o <= 1.5 * c else "gather"


def _channel_major(mode: str, c: int, o: int) -> bool:
    """Whether a conv with ``c`` inputs and ``o`` outputs runs channel-major (its narrow side --
    outputs in transform order, inputs in gather order -- has at most ``CHANNEL_MAJOR_MAX``)."""
    return (o if mode == "transform" else c) <= CHANNEL_MAJOR_MAX


def _channel_gather_index(cols: torch.Tensor, c: int) -> torch.Tensor:
    """The channel-major gather as one row gather of the [C*N, B] layout: entry (k*L + l)*N + v is
    k*N + cols[l, v] (a 2-D row gather runs 2.5x faster than the 3-D one along dim 1, session 8)."""
    L, n = cols.shape
    return (torch.arange(c, device=cols.device).view(c, 1, 1) * n + cols.unsqueeze(0)).reshape(-1)


def _channel_slot_matrix(cols: np.ndarray, o: int):
    """The channel-major transform's slot sum as a scipy CSR matrix S [O*N, L*O*N]: row k*N + v sums
    rows (l*O + k)*N + cols[l, v] of y^T [L*O*N, B] over the slots l (``cols`` [L, N])."""
    import scipy.sparse as sp

    L, n = cols.shape
    k = np.arange(o)[:, None, None]
    rows = np.broadcast_to(k * n + np.arange(n)[None, None, :], (o, L, n))
    cidx = (np.arange(L)[None, :, None] * o + k) * n + cols[None, :, :]
    return sp.csr_matrix((np.ones(o * L * n, dtype=np.float32), (rows.ravel(), cidx.ravel())),
                         shape=(o * n, L * o * n))


def _channel_slot_ops(cols: torch.Tensor, o: int, dtype=torch.float32) -> torch.Tensor:
    """:func:`_channel_slot_matrix` as a CSR tensor on ``cols``' device. One CSR product with L
    non-zeros a row in place of L*O gathers and adds: the 3-channel output conv's forward 1.6x
    faster (docs/NOTES.md, session 9). (Its transpose as the backward's scatter measured slower
    than the per-slot index_add into a reused buffer.)"""
    return scipy_to_torch_csr(_channel_slot_matrix(cols.cpu().numpy(), o), dtype).to(cols.device)


def _spiral_forward(x: torch.Tensor, w: torch.Tensor, cols: torch.Tensor, mode: str,
                    identity0: bool = False, keep: list | None = None,
                    gather_index: torch.Tensor | None = None, slot_ops: torch.Tensor | None = None) -> torch.Tensor:
    """The spiral conv without bias: x [N, B, C], w [L, C, O], cols [L, N] -> [N, B, O].

    ``gather``: gather, then project; ``transform``: project, then gather. ``identity0``: slot 0
    is the vertex itself (cols[0] = 0..N-1), so its gather is skipped. ``keep`` (gather order): a
    list that receives the gathered input, for the backward. ``gather_index``: the channel-major
    gather's :func:`_channel_gather_index` for these C channels, if the caller keeps one;
    ``slot_ops``: the channel-major transform's :func:`_channel_slot_ops` for these O outputs.

    Row-major (most convs): a loop over the L spiral slots (not over samples), per slot one row
    gather of whole [B*C] rows and one matmul, accumulated in place -- faster on CPU than
    materialising the [N, B, L*C] gather and permuting it (docs/NOTES.md). Channel-major (a side
    of <= ``CHANNEL_MAJOR_MAX`` channels: the 3-channel input and output convs): the narrow side
    laid out [C, N, B] so that the L slots are one matmul of inner size L*C (or L*O) instead of L
    matmuls of inner size 3, which run at a few GFLOP/s (2x faster for those convs,
    docs/NOTES.md, session 7).
    """
    n, b, c = x.shape
    L, o = w.shape[0], w.shape[2]
    if _channel_major(mode, c, o):
        if mode == "gather":
            # G [C*L, N*B], row k*L + l = channel k of slot l's gather (one index_select);
            # y^T = W^T G, one matmul
            if gather_index is None:
                gather_index = _channel_gather_index(cols, c)
            g = x.permute(2, 0, 1).contiguous().view(c * n, b).index_select(0, gather_index).view(c * L, n * b)
            if keep is not None:
                keep.append(g)
            return (w.permute(1, 0, 2).reshape(c * L, o).t() @ g).t().reshape(n, b, o)
        # y^T [L*O, N*B] = W^T x^T, one matmul (into a reused buffer: CPU matmuls into a fresh
        # result of this shape ran ~2x slower, session 9); then the slots' sum, one CSR product
        wt, xt = w.permute(0, 2, 1).reshape(L * o, c), x.reshape(n * b, c).t()
        if torch.is_grad_enabled() and (x.requires_grad or w.requires_grad):  # autograd's reference path
            yt = wt @ xt
        else:
            yt = torch.mm(wt, xt, out=_workspace("transform-cm-fwd", (L * o, n * b), x))
        if slot_ops is None:
            slot_ops = _channel_slot_ops(cols, o, x.dtype)
        out = torch.sparse.mm(slot_ops, yt.view(L * o * n, b))  # [O*N, B]: the slots' gather-sum
        return out.view(o, n, b).permute(1, 2, 0).contiguous()
    out = None
    if mode == "gather":
        x2 = x.reshape(n, b * c)
        gin = None
        if keep is not None:  # all slots in one index_select, kept for dW (as autograd keeps them)
            gin = x2.index_select(0, cols.reshape(-1)).view(L, n * b, c)
            keep.append(gin)
        for l in range(L):
            if gin is not None:
                g = gin[l]
            else:
                g = (x2 if l == 0 and identity0 else x2.index_select(0, cols[l])).view(n * b, c)
            out = g @ w[l] if out is None else out.addmm_(g, w[l])
    else:
        x2 = x.reshape(n * b, c)
        for l in range(L):
            y = (x2 @ w[l]).view(n, b * o)
            if not (l == 0 and identity0):
                y = y.index_select(0, cols[l])
            out = y if out is None else out.add_(y)
    return out.view(n, b, o)


_WORKSPACES = threading.local()  # per thread: two threads running passes must not share buffers


def _workspace(kind: str, shape: tuple, like: torch.Tensor) -> torch.Tensor:
    """A scratch tensor (uninitialised) for one pass's temporaries, kept across calls: a fresh
    multi-MB allocation per step is first touched page by page (a new [9, 3, 5000, 32] zero
    buffer: 1.3 ms, 0.4 ms reused; session 8). Only for tensors that never leave the function that
    fills them (nothing returned or saved for backward may be a view of one); one per (kind,
    shape, dtype, device, inference mode) and thread."""
    bufs = getattr(_WORKSPACES, "bufs", None)
    if bufs is None:
        bufs = _WORKSPACES.bufs = {}
    # tensors made under torch.inference_mode cannot be written outside it (and the reverse)
    key = (kind, tuple(shape), like.dtype, like.device, torch.is_inference_mode_enabled())
    buf = bufs.get(key)
    if buf is None:
        if len(bufs) > 64:  # many shapes (tests, several models): keep memory bounded
            bufs.clear()
        buf = bufs[key] = like.new_empty(shape)
    return buf


def _scatter_channel_major(gyt: torch.Tensor, cols: torch.Tensor, identity0: bool) -> torch.Tensor:
    """The channel-major transform's adjoint: gyt [O, N, B] scattered by every slot's spiral
    (S_l^T) into a reused buffer [L*O, N*B], row l*O + k (slot 0 copied when it is the vertex
    itself). Per slot and channel an index_add: as one CSR product it measured no faster."""
    o, n, b = gyt.shape
    L = cols.shape[0]
    g = _workspace("transform-cm", (L, o, n, b), gyt)
    for l in range(L):
        if l == 0 and identity0:
            g[0].copy_(gyt)
            continue
        g[l].zero_()
        for k in range(o):
            g[l, k].index_add_(0, cols[l], gyt[k])
    return g.view(L * o, n * b)


#: False: the U-Net's decoder up-samples and concatenates instead of :func:`up_spiral_conv` (the
#: code before session 9; ``bench_train.py --fused-ab`` times both)
FUSED_UP = True

@contextlib.contextmanager
def unfused_up():
    """Within this block the U-Net's decoder up-samples and concatenates (``FUSED_UP = False``)."""
    global FUSED_UP
    old, FUSED_UP = FUSED_UP, False
    try:
        yield
    finally:
        FUSED_UP = old


#: False: training takes autograd's backward of :func:`_spiral_forward` (the reference the
#: hand-written one is benchmarked and tested against; :func:`autograd_backward`)
OWN_BACKWARD = True


@contextlib.contextmanager
def autograd_backward():
    """Within this block spiral convs train through autograd's own backward, and the U-Net's decoder
    reads its up-sampled features through ``pool_up`` + concatenation instead of
    :func:`up_spiral_conv` (the reference path)."""
    global OWN_BACKWARD
    old, OWN_BACKWARD = OWN_BACKWARD, False
    try:
        yield
    finally:
        OWN_BACKWARD = old


#: convs whose narrow side (outputs in transform mode, inputs in gather mode) has at most this
#: many channels train channel-major -- the 3-channel input and output convs at full resolution;
#: the others per slot (docs/NOTES.md, session 7)
CHANNEL_MAJOR_MAX = 4


class _SpiralConvFn(torch.autograd.Function):
    """The spiral conv for training, with a hand-written backward (forward as
    :func:`_spiral_forward`; the same numbers as autograd's backward up to summation order).

    Autograd's backward of the slot loop allocates a zero [N, B*O] tensor and a matmul result per
    slot and, at the 3-channel output conv, runs 2 L matmuls with an inner or outer size of 3 (a
    few GFLOP/s on CPU). Here:

    - ``transform`` (y = sum_l S_l x W_l, S_l the slot's row gather), at most
      ``CHANNEL_MAJOR_MAX`` outputs: the output gradient, channel-major [O, N, B], is scattered
      (S_l^T) once per slot and channel into G [L*O, N*B]; then dx = G^T W^T and dW = G x are one
      matmul each, with inner size L*O. Wider outputs: per slot one scatter into a reused buffer,
      dx accumulated in place.
    - ``gather`` (y = sum_l (S_l x) W_l): all slots gathered with one index_select in the forward
      and kept for dW (as autograd keeps them) -- channel-major [C*L, N*B] for at most
      ``CHANNEL_MAJOR_MAX`` inputs, so that dW is one matmul; dx scattered back per slot.

    Slot 0, the vertex itself in every spiral the project builds (``identity0``), skips its
    scatter. Memory: what autograd would keep (the input, and the gathered input in gather order).
    """

    @staticmethod
    def forward(ctx, x, w, bias, cols, mode, identity0, gather_index=None, slot_ops=None):  # noqa: D401
        ctx.mode, ctx.identity0 = mode, identity0
        ctx.channel_major = _channel_major(mode, x.shape[2], w.shape[2])
        keep = [] if mode == "gather" else None
        out = _spiral_forward(x, w, cols, mode, identity0, keep, gather_index, slot_ops)
        if bias is not None:  # in place: one [N, B, O] allocation less than autograd's `y + bias`
            out.add_(bias)
        ctx.save_for_backward(x, w, cols, *(keep or ()))
        return out

    @staticmethod
    def backward(ctx, gy):
        x, w, cols = ctx.saved_tensors[:3]
        n, b, c = x.shape
        L, o = w.shape[0], w.shape[2]
        need_x, need_w, need_b = ctx.needs_input_grad[:3]
        gy = gy.contiguous()
        gx = gw = None
        gb = gy.view(-1, o).sum(0) if need_b else None
        if ctx.mode == "transform" and ctx.channel_major:
            gyt = gy.permute(2, 0, 1).contiguous()  # [O, N, B]
            gm = _scatter_channel_major(gyt, cols, ctx.identity0)  # row l*O + j
            if need_x:
                wt = w.permute(1, 0, 2).reshape(c, L * o)  # [C, L*O], column l*O + j
                gx = (gm.t() @ wt.t()).view(n, b, c)
            if need_w:
                gw = _nn(gm, x.reshape(n * b, c)).view(L, o, c).transpose(1, 2)
        elif ctx.mode == "transform":
            gy2 = gy.view(n, b * o)
            x2 = x.reshape(n * b, c)
            gx2 = None  # the first slot's product starts it (no zero fill)
            gws = []
            gl = _workspace("transform-slot", (n, b * o), gy)
            for l in range(L):
                if l == 0 and ctx.identity0:
                    gm = gy2.view(n * b, o)
                else:
                    gm = gl.zero_().index_add_(0, cols[l], gy2).view(n * b, o)
                if need_x:
                    gx2 = gm @ w[l].t() if gx2 is None else gx2.addmm_(gm, w[l].t())
                if need_w:
                    gws.append(_tn(x2, gm))
            gx = gx2.view(n, b, c) if need_x else None
            gw = torch.stack(gws) if need_w else None
        elif ctx.channel_major:  # gather, channel-major G [C*L, N*B] kept from the forward
            g = ctx.saved_tensors[3]
            go = gy.view(n * b, o)
            if need_w:
                gw = _nn(g, go).view(c, L, o).transpose(0, 1)
            if need_x:
                dg = (w.permute(1, 0, 2).reshape(c * L, o) @ go.t()).view(c, L, n, b)
                gxt = gy.new_zeros(c, n, b)
                for k in range(c):
                    for l in range(L):
                        gxt[k].index_add_(0, cols[l], dg[k, l])
                gx = gxt.permute(1, 2, 0).contiguous()
        else:
            go = gy.view(n * b, o)
            if need_x:
                # slot 0, the vertex itself, starts the sum (no zero fill)
                gx = (go @ w[0].t()).view(n, b * c) if ctx.identity0 else gy.new_zeros(n, b * c)
                for l in range(1 if ctx.identity0 else 0, L):
                    gx.index_add_(0, cols[l], (go @ w[l].t()).view(n, b * c))
                gx = gx.view(n, b, c)
            if need_w:
                gin = ctx.saved_tensors[3]
                gw = torch.stack([_tn(gin[l], go) for l in range(L)])
        return gx, gw, gb, None, None, None, None, None


def up_spiral_operator(up, spirals):
    """The sparse operator A [N, L*Nc] = [S_0 U | S_1 U | ... | S_{L-1} U] of a spiral conv that
    reads up-sampled features: ``up`` U [N, Nc] (scipy, the hierarchy's up-sampling), ``spirals``
    [N, L] (the conv's spirals, slot l's row gather S_l). Row v, column block l holds U's row
    ``spirals[v, l]``: sum_l S_l U (h W_l) = A P with P the coarse-level products stacked slot by
    slot (:func:`up_spiral_conv`)."""
    import scipy.sparse as sp

    u = sp.csr_matrix(up)
    cols = np.asarray(spirals, dtype=np.int64)
    return sp.hstack([u[cols[:, l]] for l in range(cols.shape[1])], format="csr")


def _up_products(h: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """P [L*Nc, B*O]: slot l's block is h W_l for h [Nc, B, Cu], w [L, Cu, O] (one matmul with
    L*O outputs, then laid out slot-major for the sparse product)."""
    nc, b, cu = h.shape
    L, o = w.shape[0], w.shape[2]
    p = h.reshape(nc * b, cu) @ w.permute(1, 0, 2).reshape(cu, L * o)
    return p.view(nc, b, L, o).permute(2, 0, 1, 3).reshape(L * nc, b * o)


class _UpSpiralFn(torch.autograd.Function):
    """y = A P(h, w) (:func:`up_spiral_conv`) with its backward: dP = A^T dy, then dh = dP W^T and
    dW = h^T dP at the coarse level, each one matmul."""

    @staticmethod
    def forward(ctx, h, w, a, at):  # noqa: D401
        ctx.at = at
        ctx.save_for_backward(h, w)
        return torch.sparse.mm(a, _up_products(h, w)).view(a.shape[0], h.shape[1], w.shape[2])

    @staticmethod
    def backward(ctx, gy):
        h, w = ctx.saved_tensors
        nc, b, cu = h.shape
        L, o = w.shape[0], w.shape[2]
        gp = torch.sparse.mm(ctx.at, gy.reshape(gy.shape[0], b * o).contiguous())  # [L*Nc, B*O]
        gp = gp.view(L, nc, b, o).permute(1, 2, 0, 3).reshape(nc * b, L * o)
        gh = gw = None
        if ctx.needs_input_grad[0]:
            gh = (gp @ w.permute(1, 0, 2).reshape(cu, L * o).t()).view(nc, b, cu)
        if ctx.needs_input_grad[1]:
            gw = _tn(h.reshape(nc * b, cu), gp).view(cu, L, o).transpose(0, 1)
        return gh, gw, None, None


def up_spiral_conv(h: torch.Tensor, w: torch.Tensor, a: torch.Tensor, at: torch.Tensor) -> torch.Tensor:
    """The spiral conv (no bias) of up-sampled coarse features, without up-sampling them: h [Nc, B, Cu]
    (vertex-major, the coarser level), w [L, Cu, O] (the conv's weights for these channels), ``a`` /
    ``at`` the CSR tensors of :func:`up_spiral_operator` and its transpose -> [N, B, O].

    Equals ``SpiralConv`` of ``sparse_pool(U, U^T, h)``: sum_l S_l (U h) W_l = sum_l (S_l U)(h W_l),
    so the products run at the coarse level (4x fewer rows, one matmul of L*O outputs) and the
    up-sampling and the spiral gather are one sparse product. The U-Net's decoder convs read
    [up-sampled ; skip] this way (the skip's share through the ordinary conv): no up-sampled copy,
    no channel concatenation (docs/NOTES.md, session 9)."""
    if torch.is_grad_enabled() and (h.requires_grad or w.requires_grad):
        return _UpSpiralFn.apply(h, w, a, at)
    return torch.sparse.mm(a, _up_products(h, w)).view(a.shape[0], h.shape[1], w.shape[2])


def _up_channel_major_operator(up, spirals: np.ndarray, o: int):
    """The channel-major output conv's whole slot sum over [U h ; skip] as one sparse operator
    [O*N, L*O*(Nc + N)] (scipy CSR): row k*N + v sums, over the slots l, column (l*O + k)*Nc + j of
    the coarse products (weight U[spirals[v, l], j]) and, after them, the skip's products as
    :func:`_channel_slot_matrix` sums them (the layout of :func:`_spiral_forward`'s channel-major
    transform). ``spirals`` [N, L]."""
    import scipy.sparse as sp

    u = sp.csr_matrix(up)
    n, nc = u.shape
    L = spirals.shape[1]
    rows, cidx, vals = [], [], []
    for l in range(L):
        ul = u[spirals[:, l]].tocoo()
        for k in range(o):
            rows.append(k * n + ul.row)
            cidx.append((l * o + k) * nc + ul.col)
            vals.append(ul.data.astype(np.float32))
    coarse = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cidx))),
                           shape=(o * n, L * o * nc))
    return sp.hstack([coarse, _channel_slot_matrix(spirals.T, o)], format="csr")


class UpSampling:
    """One level's up-sampling U [N, Nc] (scipy) with the sparse operators the decoder's fused
    convs read [U h ; skip] through (:meth:`SpiralConv.forward_up`): ``a`` / ``at`` =
    :func:`up_spiral_operator` of U and ``spirals`` and its transpose (CSR tensors), and, built on
    first use per output width, the channel-major output conv's
    :func:`_up_channel_major_operator` (and the transpose of its coarse block, for the backward).
    ``apply(fn)`` maps the tensors (device / dtype moves)."""

    def __init__(self, up, spirals):
        import scipy.sparse as sp

        self.u = sp.csr_matrix(up)
        self.spirals = np.asarray(spirals, dtype=np.int64)
        op = up_spiral_operator(self.u, self.spirals)
        self.a, self.at = scipy_to_torch_csr(op), scipy_to_torch_csr(op.T)
        self._cm: dict = {}

    def channel_major(self, o: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        key = (o, like.dtype, like.device)
        ops = self._cm.get(key)
        if ops is None:
            m = _up_channel_major_operator(self.u, self.spirals, o)
            nc = self.u.shape[1]
            coarse_t = m[:, :self.spirals.shape[1] * o * nc].T
            ops = self._cm[key] = (scipy_to_torch_csr(m, like.dtype).to(like.device),
                                   scipy_to_torch_csr(coarse_t, like.dtype).to(like.device))
        return ops

    def apply(self, fn) -> None:
        self.a, self.at = fn(self.a), fn(self.at)
        self._cm.clear()


def _up_cm_forward(h, s, w, bias, acm) -> torch.Tensor:
    """The channel-major output conv of [U h ; s]: both parts' products y^T = W^T x^T into one reused
    buffer [L*O*(Nc + N), B], one CSR product with ``acm`` -> [N, B, O] (+ bias)."""
    nc, b, cu = h.shape
    n, cs = s.shape[0], s.shape[2]
    L, o = w.shape[0], w.shape[2]
    y = _workspace("up-cm-fwd", (L * o * (nc + n), b), s)
    torch.mm(w[:, :cu].permute(0, 2, 1).reshape(L * o, cu), h.reshape(nc * b, cu).t(),
             out=y[:L * o * nc].view(L * o, nc * b))
    torch.mm(w[:, cu:].permute(0, 2, 1).reshape(L * o, cs), s.reshape(n * b, cs).t(),
             out=y[L * o * nc:].view(L * o, n * b))
    # laid out [B, N, O] (returned as its [N, B, O] view): the network's output is batch-major
    out = torch.sparse.mm(acm, y).view(o, n, b).permute(2, 1, 0).contiguous().transpose(0, 1)
    return out if bias is None else out.add_(bias)


class _UpSpiralCMFn(torch.autograd.Function):
    """:func:`_up_cm_forward` with its backward: the output gradient channel-major [O, N, B]; the
    coarse part's adjoint one CSR product (the operator's coarse block, transposed), the skip's the
    per-slot index_add into a reused buffer (as the channel-major transform's); then dx and dW one
    matmul each per part."""

    @staticmethod
    def forward(ctx, h, s, w, bias, acm, aup_t, cols, identity0):  # noqa: D401
        ctx.aup_t, ctx.identity0 = aup_t, identity0
        ctx.save_for_backward(h, s, w, cols)
        return _up_cm_forward(h, s, w, bias, acm)

    @staticmethod
    def backward(ctx, gy):
        h, s, w, cols = ctx.saved_tensors
        nc, b, cu = h.shape
        n, cs = s.shape[0], s.shape[2]
        L, o = w.shape[0], w.shape[2]
        gyt = gy.permute(2, 0, 1).contiguous()  # [O, N, B]
        gb = gyt.view(o, -1).sum(1) if ctx.needs_input_grad[3] else None
        gmu = torch.sparse.mm(ctx.aup_t, gyt.view(o * n, b)).view(L * o, nc * b)  # row l*O + k
        gms = _scatter_channel_major(gyt, cols, ctx.identity0)
        wu = w[:, :cu].permute(1, 0, 2).reshape(cu, L * o)
        ws = w[:, cu:].permute(1, 0, 2).reshape(cs, L * o)
        gh = (gmu.t() @ wu.t()).view(nc, b, cu) if ctx.needs_input_grad[0] else None
        gs = (gms.t() @ ws.t()).view(n, b, cs) if ctx.needs_input_grad[1] else None
        gw = None
        if ctx.needs_input_grad[2]:
            gw = torch.cat([_nn(gmu, h.reshape(nc * b, cu)).view(L, o, cu).transpose(1, 2),
                            _nn(gms, s.reshape(n * b, cs)).view(L, o, cs).transpose(1, 2)], dim=1)
        return gh, gs, gw, gb, None, None, None, None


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
        # slot 0 is the vertex itself in every spiral this project builds: its gather is a copy
        self.identity0 = bool(torch.equal(idx[:, 0], torch.arange(idx.shape[0])))
        self._gather_index = {}  # (channels, device) -> _channel_gather_index, built on first use
        self._slot_ops = {}  # (outputs, dtype, device) -> _channel_slot_ops, built on first use
        self.weight = nn.Parameter(torch.empty(self.length * self.in_ch, self.out_ch))
        self.bias = nn.Parameter(torch.zeros(self.out_ch)) if bias else None
        if mode == "auto":
            mode = _auto_mode(self.in_ch, self.out_ch)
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
        """x [N, B, in_ch] -> [N, B, out_ch] (:func:`_spiral_forward`; training backward
        :class:`_SpiralConvFn`)."""
        return self._conv(x, self.weight.view(self.length, self.in_ch, self.out_ch), self.bias, self.mode)

    def forward_channels(self, x: torch.Tensor, start: int, bias: bool = True) -> torch.Tensor:
        """The conv of the input channels ``start : start + x.shape[2]`` alone (the others taken as 0),
        x [N, B, C'] -> [N, B, out_ch]. The conv is linear in its input, so the conv of a channel
        concatenation is the sum of the parts (each with the bias at most once): a constant part
        can be computed once and reused. The evaluation order is picked for these channels."""
        c = x.shape[2]
        w = self.weight.view(self.length, self.in_ch, self.out_ch)[:, start:start + c]
        return self._conv(x, w, self.bias if bias else None, _auto_mode(c, self.out_ch))

    def forward_up(self, h: torch.Tensor, skip: torch.Tensor, up: UpSampling) -> torch.Tensor:
        """The conv of [U h ; skip] (channels: the up-sampled coarse features first) without forming
        it: h [Nc, B, Cu] at the coarser level, skip [N, B, in_ch - Cu], ``up`` the level's
        :class:`UpSampling` (U and these spirals) -> [N, B, out_ch]. The same sums as
        ``forward(cat([pool_up(h), skip]))`` in another order: :func:`up_spiral_conv` for the
        coarse channels plus the skip's conv; a channel-major conv (the 3-channel output conv)
        sums both parts' slots in one sparse product instead (:class:`_UpSpiralCMFn`)."""
        cu, cs = h.shape[2], skip.shape[2]
        if cu + cs != self.in_ch:
            raise ValueError(f"forward_up: expected {self.in_ch} channels in all, found {cu} + {cs}")
        w = self.weight.view(self.length, self.in_ch, self.out_ch)
        if _auto_mode(cs, self.out_ch) == "transform" and _channel_major("transform", cs, self.out_ch):
            acm, aup_t = up.channel_major(self.out_ch, skip)
            if torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in (h, skip, w, self.bias)):
                return _UpSpiralCMFn.apply(h, skip, w, self.bias, acm, aup_t, self.indices, self.identity0)
            return _up_cm_forward(h, skip, w, self.bias, acm)
        y = up_spiral_conv(h, w[:, :cu], up.a, up.at)
        ys = self.forward_channels(skip, cu, bias=True)
        return y + ys if torch.is_grad_enabled() else y.add_(ys)  # (a custom Function's output is a view)

    def _conv(self, x: torch.Tensor, w: torch.Tensor, bias: torch.Tensor | None, mode: str) -> torch.Tensor:
        gidx = None
        if mode == "gather" and _channel_major(mode, x.shape[2], w.shape[2]):
            key = (x.shape[2], self.indices.device)
            gidx = self._gather_index.get(key)
            if gidx is None:
                gidx = self._gather_index[key] = _channel_gather_index(self.indices, x.shape[2])
        ops = None
        if mode == "transform" and _channel_major(mode, x.shape[2], w.shape[2]):
            key = (w.shape[2], x.dtype, self.indices.device)
            ops = self._slot_ops.get(key)
            if ops is None:
                ops = self._slot_ops[key] = _channel_slot_ops(self.indices, w.shape[2], x.dtype)
        if OWN_BACKWARD and torch.is_grad_enabled() and (x.requires_grad or w.requires_grad
                                                          or (bias is not None and bias.requires_grad)):
            return _SpiralConvFn.apply(x, w, bias, self.indices, mode, self.identity0, gidx, ops)
        y = _spiral_forward(x, w, self.indices, mode, self.identity0, gather_index=gidx, slot_ops=ops)
        return y if bias is None else y.add_(bias)  # (a fresh tensor: in place saves an allocation)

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
        return self._condition(self.conv(x), c)

    def forward_up(self, h: torch.Tensor, skip: torch.Tensor, up: UpSampling, c: torch.Tensor) -> torch.Tensor:
        """The block on [U h ; skip] without forming it (:meth:`SpiralConv.forward_up`)."""
        return self._condition(self.conv.forward_up(h, skip, up), c)

    def _condition(self, h: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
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


__all__ = ["SpiralConv", "ConditionedSpiralBlock", "sparse_pool", "scipy_to_torch_csr", "up_spiral_conv",
           "up_spiral_operator", "UpSampling"]
