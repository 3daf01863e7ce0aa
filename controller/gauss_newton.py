"""The Gauss-Newton system ``J^T J``, ``J^T e`` of the four nets without forming ``J``.

The Levenberg-Marquardt trainers (:mod:`nmpc.controller.train`) need, per net, the Gram
matrix of the per-sample parameter Jacobian and its product with the residuals. Forming
``J`` (N rows x P columns per net) and multiplying costs ``N P^2``; for a net with one
tanh hidden layer most of it is wasted, because the rows have a product structure.

With ``x~ = [x, 1]`` (m columns), ``s = 1 - tanh(a)^2`` (H), ``h~ = [tanh(a), 1]`` and
output weights ``W2`` (O x H), the row of output ``o`` is

* first layer (``W1`` and ``b1`` together): ``d y_o / d W1~[h, a] = W2[o, h] s_h x~_a``;
* output layer: ``d y_o / d W2~[o', k] = delta(o, o') h~_k``.

So, summed over the samples and the outputs,

* ``G11[(h,a),(k,b)] = C[h,k] T[(h,k),(a,b)]`` with ``C = W2^T W2`` and
  ``T = sum_n (s_h s_k)(x~_a x~_b)``: one product of the (N x H(H+1)/2) pair table of
  ``s`` with the (N x m(m+1)/2) pair table of ``x~`` (symmetry on both sides);
* ``G12[(h,a),(o,k)] = W2[o,h] sum_n s_h x~_a h~_k``;
* ``G22 = I_O (x) sum_n h~ h~^T``;

and ``J^T e`` is ``sum_n (s * (e W2)) x~^T`` and ``sum_n e h~^T``. The cost per net is
``N H^2 m^2 / 4`` instead of ``N O P^2`` (4-10x less on the built-in nets) and no array
of N x P is kept: the rows are taken in chunks. Nets with more hidden layers take
:meth:`NetParams.jacobian` and the plain product.

For the per-net context trainer, whose unknowns also include one context ``z_e`` (k) per
training episode (inputs ``x[..., n_in:]``, weights ``U = W1[:, n_in:]``), the same
tables give the cross terms with the contexts, summed per episode through a one-hot
(E x N) matrix: ``d y_o / d z_c = sum_h W2[o,h] s_h U[h,c]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nmpc.controller.fastpred import NetParams

__all__ = ["GNSystem", "gn_system"]

_CHUNK = 1024  # rows per block of the sums (bounds the temporary tables)


@dataclass
class GNSystem:
    """``J^T J`` (4, P, P) and ``J^T e`` (4, P) over the weights (the order of
    :meth:`NetParams.flat`), the outputs ``y`` (4, N, O), and, when per-episode contexts
    were asked for, ``J_theta^T J_z`` (4, P, E, k), the block-diagonal ``J_z^T J_z``
    (4, E, k, k) and ``J_z^T e`` (4, E, k)."""

    JtJ: np.ndarray
    g: np.ndarray
    y: np.ndarray
    Jtz: np.ndarray | None = None
    Jzz: np.ndarray | None = None
    gz: np.ndarray | None = None


def _flat_order(H: int, n: int, O: int) -> np.ndarray:
    """For each parameter in the combined order ``[W1~ (H, n+1), W2~ (O, H+1)]`` (biases
    as the last column), its index in :meth:`NetParams.flat` ``[W1, b1, W2, b2]``."""
    h, a = np.divmod(np.arange(H * (n + 1)), n + 1)
    first = np.where(a < n, h * n + a, H * n + h)
    off = H * n + H
    o, k = np.divmod(np.arange(O * (H + 1)), H + 1)
    second = np.where(k < H, off + o * H + k, off + O * H + o)
    return np.concatenate([first, second])


def _pairs(n: int) -> tuple[int, np.ndarray]:
    """Number of the upper-triangle index pairs (i <= j, row by row) of an n x n matrix and
    the symmetric (n, n) map to each pair's number."""
    i, j = np.triu_indices(n)
    where = np.empty((n, n), dtype=np.intp)
    where[i, j] = np.arange(i.size)
    where[j, i] = np.arange(i.size)
    return i.size, where


def _pair_table(a: np.ndarray, out: np.ndarray) -> None:
    """``out[:, pair(i, j)] = a[:, i] * a[:, j]`` for i <= j (the order of ``_pairs``),
    ``a`` (4, F, c), written in place."""
    o, F = 0, a.shape[1]
    for i in range(F):
        np.multiply(a[:, i : i + 1], a[:, i:], out=out[:, o : o + F - i])
        o += F - i


def _runs(ep: np.ndarray) -> list[tuple[int, int, int]]:
    """Maximal runs of equal values in ``ep``: (start, stop, value)."""
    cut = np.flatnonzero(np.diff(ep)) + 1
    starts = np.concatenate([[0], cut])
    stops = np.concatenate([cut, [ep.size]])
    return [(int(a), int(b), int(ep[a])) for a, b in zip(starts, stops, strict=True)]


def gn_system(
    p: NetParams,
    x: np.ndarray,
    t: np.ndarray,
    episode: np.ndarray | None = None,
    n_episodes: int = 0,
    n_in: int | None = None,
    forward: tuple[np.ndarray, np.ndarray] | None = None,
    gram_dtype: type = np.float64,
) -> GNSystem:
    """The Gauss-Newton system of the nets ``p`` on normalised inputs ``x`` (4, N, n) and
    targets ``t`` (4, N, O), residuals ``e = y - t``.

    ``forward``: the outputs ``y`` (4, N, O) and hidden activations (4, N, H) of ``p`` on
    ``x`` where the caller has them already (a Levenberg-Marquardt trainer's accepted
    trial), so that they are not computed again (one-hidden-layer nets).

    ``gram_dtype``: the precision of the products of the ``J^T J`` tables (``np.float32``
    halves their cost; the chunks are summed and ``J^T e`` is formed in double precision).

    ``episode`` (N,) (values in ``[0, n_episodes)``) and ``n_in``: also the context blocks,
    for contexts that are the inputs ``x[..., n_in:]``, one per episode. Rows grouped by
    episode are summed run by run (fastest); any order gives the same sums.
    """
    ctx = episode is not None
    if ctx and n_in is None:
        raise ValueError("n_in is needed with episode")
    if len(p.weights) != 2:
        return _explicit(p, x, t, episode, n_episodes, n_in)
    W1, W2 = p.weights
    nj, N, n = x.shape
    H, O = W1.shape[1], W2.shape[1]
    m = n + 1
    nh, wh = _pairs(H)
    nx, wx = _pairs(m)
    T = np.zeros((nj, nh, nx))
    K = np.zeros((nj, H * m, H + 1))
    Hh = np.zeros((nj, H + 1, H + 1))
    g1 = np.zeros((nj, H, m))
    g2 = np.zeros((nj, O, H + 1))
    E, k = n_episodes, n - (n_in if n_in is not None else n)
    if ctx:
        U = W1[:, :, n - k :]  # (4, H, k)
        Jtz1 = np.zeros((nj, E, H, m, k))
        Jtz2 = np.zeros((nj, E, O, H + 1, k))
        Jzz = np.zeros((nj, E, k, k))
        gz = np.zeros((nj, E, k))
    ys = []
    W2T = W2.transpose(0, 2, 1)  # (4, H, O)
    C0 = min(_CHUNK, N)
    # work arrays, features first (4, F, rows), filled in place chunk after chunk (fresh
    # large temporaries per chunk cost more than the arithmetic)
    xtT = np.empty((nj, m, C0))
    xtT[:, n] = 1.0
    htT = np.empty((nj, H + 1, C0))
    htT[:, H] = 1.0
    sT = np.empty((nj, H, C0))
    S2: np.ndarray = np.empty((nj, nh, C0), dtype=gram_dtype)
    X2: np.ndarray = np.empty((nj, nx, C0), dtype=gram_dtype)
    Z = np.empty((nj, H, m, C0), dtype=gram_dtype)
    lo_prec = np.dtype(gram_dtype) != np.float64
    xtL = np.empty((nj, m, C0), dtype=gram_dtype) if lo_prec else xtT
    htL = np.empty((nj, H + 1, C0), dtype=gram_dtype) if lo_prec else htT
    sL = np.empty((nj, H, C0), dtype=gram_dtype) if lo_prec else sT
    for lo in range(0, N, C0):
        xc = x[:, lo : lo + C0]
        c = xc.shape[1]
        if forward is None:
            y, acts = p._forward_acts(xc)
            hc = acts[1]
        else:
            y, hc = forward[0][:, lo : lo + C0], forward[1][:, lo : lo + C0]
        ys.append(y)
        eT = (y - t[:, lo : lo + C0]).transpose(0, 2, 1)  # (4, O, c)
        xt, ht, s = xtT[..., :c], htT[..., :c], sT[..., :c]
        xt[:, :n] = xc.transpose(0, 2, 1)
        ht[:, :H] = hc.transpose(0, 2, 1)
        np.multiply(ht[:, :H], ht[:, :H], out=s)
        np.subtract(1.0, s, out=s)
        if lo_prec:
            xl, hl, sl_ = xtL[..., :c], htL[..., :c], sL[..., :c]
            xl[...], hl[...], sl_[...] = xt, ht, s
        else:
            xl, hl, sl_ = xt, ht, s
        _pair_table(sl_, S2[..., :c])
        _pair_table(xl, X2[..., :c])
        T += S2[..., :c] @ X2[..., :c].transpose(0, 2, 1)
        np.multiply(sl_[:, :, None, :], xl[:, None, :, :], out=Z[..., :c])
        K += Z[..., :c].reshape(nj, H * m, c) @ hl.transpose(0, 2, 1)
        Hh += hl @ hl.transpose(0, 2, 1)
        g1 += (s * (W2T @ eT)) @ xt.transpose(0, 2, 1)
        g2 += eT @ ht.transpose(0, 2, 1)
        if ctx:
            assert episode is not None
            # d y_o / d z_c = sum_h W2[o,h] s_h U[h,c]: (4, k, O, c); the first layer's
            # cross weight s_h sum_o W2[o,h] jz_oc: (4, k, H, c)
            jz = np.einsum("ioh,ihn,ihc->icon", W2, s, U)
            w1 = s[:, None] * (W2T[:, None] @ jz)
            for a, b, ep in _runs(episode[lo : lo + c]):
                xr, hr, jr = xt[..., a:b], ht[..., a:b], jz[..., a:b]
                Jtz1[:, ep] += (w1[..., a:b] @ xr[:, None].transpose(0, 1, 3, 2)).transpose(
                    0, 2, 3, 1
                )
                Jtz2[:, ep] += (jr @ hr[:, None].transpose(0, 1, 3, 2)).transpose(0, 2, 3, 1)
                jf = jr.reshape(nj, k, O * (b - a))
                Jzz[:, ep] += jf @ jf.transpose(0, 2, 1)
                gz[:, ep] += (jr * eT[:, None, :, a:b]).sum(axis=(2, 3))
    C = W2T @ W2  # (4, H, H)
    G11 = C[:, :, None, :, None] * T[:, wh[:, None, :, None], wx[None, :, None, :]]
    G12 = W2T[:, :, None, :, None] * K.reshape(nj, H, m, 1, H + 1)
    nA, nB = H * m, O * (H + 1)
    G = np.empty((nj, nA + nB, nA + nB))
    G[:, :nA, :nA] = G11.reshape(nj, nA, nA)
    G[:, :nA, nA:] = G12.reshape(nj, nA, nB)
    G[:, nA:, :nA] = G[:, :nA, nA:].transpose(0, 2, 1)
    G[:, nA:, nA:] = 0.0
    for o in range(O):
        sl = slice(nA + o * (H + 1), nA + (o + 1) * (H + 1))
        G[:, sl, sl] = Hh
    gc = np.concatenate([g1.reshape(nj, nA), g2.reshape(nj, nB)], axis=1)
    order = _flat_order(H, n, O)
    JtJ = np.empty_like(G)
    JtJ[:, order[:, None], order[None, :]] = G
    g = np.empty_like(gc)
    g[:, order] = gc
    out = GNSystem(JtJ, g, np.concatenate(ys, axis=1) if forward is None else forward[0])
    if ctx:
        tz = np.concatenate(
            [Jtz1.reshape(nj, E, nA, k), Jtz2.reshape(nj, E, nB, k)], axis=2
        ).transpose(0, 2, 1, 3)
        Jtz = np.empty_like(tz)
        Jtz[:, order] = tz
        out.Jtz, out.Jzz, out.gz = Jtz, Jzz, gz
    return out


def _explicit(
    p: NetParams,
    x: np.ndarray,
    t: np.ndarray,
    episode: np.ndarray | None,
    n_episodes: int,
    n_in: int | None,
) -> GNSystem:
    """:func:`gn_system` from the formed Jacobian (any number of hidden layers)."""
    y, J = p.jacobian(x)
    nj, N, O, P = J.shape
    Jf = J.reshape(nj, N * O, P)
    e = (y - t).reshape(nj, N * O)
    out = GNSystem(Jf.transpose(0, 2, 1) @ Jf, np.einsum("inp,in->ip", Jf, e), y)
    if episode is not None:
        assert n_in is not None
        onehot = (episode[None, :] == np.arange(n_episodes)[:, None]).astype(np.float64)
        U = p.weights[0][:, :, n_in:]
        h1 = p.weights[0].shape[1]
        off = h1 * x.shape[2]
        jz = np.einsum("inoh,ihk->inok", J[..., off : off + h1], U)
        out.Jtz = np.einsum("en,inop,inoc->ipec", onehot, J, jz)
        out.Jzz = np.einsum("en,inoc,inod->iecd", onehot, jz, jz)
        out.gz = np.einsum("en,inoc,ino->iec", onehot, jz, y - t)
    return out
