"""The Gauss-Newton system without the formed Jacobian, against torch autograd."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_fastpred import CONFIGS, _random_model

import nmpc.controller.gauss_newton as gn
from nmpc.controller.fastpred import NetParams

torch.set_num_threads(1)


def _autograd(m: object, p: NetParams, x: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per net: the per-sample Jacobian (N, O, P) w.r.t. the flat parameters and the one
    w.r.t. the inputs (N, O, n), both by torch autograd."""
    J_theta, J_x = [], []
    for i, net in enumerate(m.nets):  # type: ignore[attr-defined]
        params = dict(net.named_parameters())
        xi = torch.as_tensor(x[i])

        def f(
            *flat: torch.Tensor, net: torch.nn.Module = net, xi: torch.Tensor = xi
        ) -> torch.Tensor:
            return torch.func.functional_call(net, dict(zip(params, flat, strict=True)), (xi,))

        Jt = torch.autograd.functional.jacobian(f, tuple(params.values()))
        n = x.shape[1]
        J_theta.append(torch.cat([j.reshape(n, p.n_out, -1) for j in Jt], dim=-1).numpy())
        Jx = torch.func.vmap(torch.func.jacrev(lambda v, net=net: net(v[None])[0]))(xi)
        J_x.append(Jx.detach().numpy())
    return J_theta, J_x


@pytest.mark.parametrize("ci", range(len(CONFIGS)))
def test_gauss_newton_system_equals_the_autograd_jacobian_products(
    ci: int, rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``J^T J`` and ``J^T e`` of every net, and, for two inputs taken as per-episode
    contexts, the cross blocks, the per-episode ``J_z^T J_z`` and ``J_z^T e``: equal to the
    products of the autograd Jacobians. Chunks of 64 rows (three, the last partial) and
    episodes in no order (many runs) exercise the sums."""
    monkeypatch.setattr(gn, "_CHUNK", 64)
    m = _random_model(CONFIGS[ci], 50 + ci)
    p = m.params()
    N = 150
    q, dq, V = rng.normal(size=(N, 4)), rng.normal(size=(N, 4)), rng.uniform(-24, 24, (N, 4))
    x = p.inputs(q, dq, V)
    t = rng.normal(size=(4, N, p.n_out))
    J_theta, J_x = _autograd(m, p, x)
    out = gn.gn_system(p, x, t)
    e = p.forward(x) - t
    np.testing.assert_allclose(out.y, p.forward(x), atol=1e-13, rtol=0)
    for i in range(4):
        Jf = J_theta[i].reshape(N * p.n_out, -1)
        scale = np.abs(Jf.T @ Jf).max()
        np.testing.assert_allclose(out.JtJ[i], Jf.T @ Jf, atol=1e-11 * scale, rtol=0)
        np.testing.assert_allclose(out.g[i], Jf.T @ e[i].ravel(), atol=1e-11 * scale, rtol=0)

    # the last two inputs as contexts, one per episode of 7, rows in random order
    n_in, E = x.shape[2] - 2, 7
    ep = rng.integers(0, E, N)
    out = gn.gn_system(p, x, t, ep, E, n_in)
    assert out.Jtz is not None and out.Jzz is not None and out.gz is not None
    for i in range(4):
        jz = J_x[i][:, :, n_in:]  # (N, O, 2)
        for k in range(E):
            r = ep == k
            want_tz = np.einsum("nop,noc->pc", J_theta[i][r], jz[r])
            want_zz = np.einsum("noc,nod->cd", jz[r], jz[r])
            want_gz = np.einsum("noc,no->c", jz[r], e[i][r])
            np.testing.assert_allclose(out.Jtz[i, :, k], want_tz, atol=1e-10, rtol=0)
            np.testing.assert_allclose(out.Jzz[i, k], want_zz, atol=1e-10, rtol=0)
            np.testing.assert_allclose(out.gz[i, k], want_gz, atol=1e-10, rtol=0)


def test_rows_in_episode_runs_give_the_sums_of_any_order(rng: np.random.Generator) -> None:
    """Sorting the rows by episode (few runs) changes the sums only by rounding."""
    m = _random_model(CONFIGS[6], 7)
    p = m.params()
    N = 300
    q, dq, V = rng.normal(size=(N, 4)), rng.normal(size=(N, 4)), rng.uniform(-24, 24, (N, 4))
    x, t = p.inputs(q, dq, V), rng.normal(size=(4, N, p.n_out))
    ep = rng.integers(0, 5, N)
    o = np.argsort(ep, kind="stable")
    a = gn.gn_system(p, x, t, ep, 5, x.shape[2] - 1)
    b = gn.gn_system(p, x[:, o], t[:, o], ep[o], 5, x.shape[2] - 1)
    for f in ("JtJ", "g", "Jtz", "Jzz", "gz"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="n_in"):
        gn.gn_system(p, x, t, ep, 5)


@pytest.mark.parametrize("ci", [0, 2, 6])
def test_a_given_forward_and_single_precision_tables_give_the_same_system(
    ci: int, rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``forward`` (the trainer's accepted trial) gives the system computed from scratch,
    to rounding, contexts included; ``gram_dtype = float32`` changes ``J^T J`` only by
    single-precision rounding of its sums (1e-5 of its largest entry) and leaves ``J^T e``
    and the context blocks as they are."""
    monkeypatch.setattr(gn, "_CHUNK", 64)
    p = _random_model(CONFIGS[ci], 80 + ci).params()
    N = 150
    q, dq, V = rng.normal(size=(N, 4)), rng.normal(size=(N, 4)), rng.uniform(-24, 24, (N, 4))
    x, t = p.inputs(q, dq, V), rng.normal(size=(4, N, p.n_out))
    ep, n_in = rng.integers(0, 5, N), x.shape[2] - 1
    fw = p.forward_flat(p.flat(), x)
    ref = gn.gn_system(p, x, t, ep, 5, n_in)
    given = gn.gn_system(p, x, t, ep, 5, n_in, forward=fw)
    single = gn.gn_system(p, x, t, ep, 5, n_in, forward=fw, gram_dtype=np.float32)
    for f in ("JtJ", "g", "Jtz", "Jzz", "gz"):
        np.testing.assert_allclose(getattr(given, f), getattr(ref, f), rtol=1e-12, atol=1e-12)
        if f != "JtJ":
            np.testing.assert_allclose(getattr(single, f), getattr(ref, f), rtol=1e-12, atol=1e-12)
    scale = np.abs(ref.JtJ).max()
    err = np.abs(single.JtJ - ref.JtJ).max()
    assert 0.0 < err < 1e-5 * scale, err / scale


@pytest.mark.parametrize("ci", [0, 4, 6])
def test_forward_flat_of_some_nets_is_their_forward(ci: int, rng: np.random.Generator) -> None:
    """:meth:`NetParams.forward_flat` of a subset of the nets at other parameters gives
    the outputs and last hidden activations of :meth:`with_flat` ... ``forward`` for those
    nets; ``single_tanh`` stays within single-precision rounding of it."""
    p = _random_model(CONFIGS[ci], 90 + ci).params()
    N = 40
    q, dq, V = rng.normal(size=(N, 4)), rng.normal(size=(N, 4)), rng.uniform(-24, 24, (N, 4))
    x = p.inputs(q, dq, V)
    theta = p.flat() + 0.1 * rng.normal(size=p.flat().shape)
    other = p.with_flat(theta)
    y_all, acts = other._forward_acts(x)
    for nets in (np.array([0, 1, 2, 3]), np.array([2]), np.array([3, 1])):
        y, h = p.forward_flat(theta[nets], x[nets], nets)
        np.testing.assert_allclose(y, y_all[nets], rtol=0, atol=1e-13)
        np.testing.assert_allclose(h, acts[-1][nets], rtol=0, atol=1e-15)
        y1, h1 = p.forward_flat(theta[nets], x[nets], nets, single_tanh=True)
        assert 0.0 < np.abs(h1 - h).max() < 1e-6
        np.testing.assert_allclose(y1, y, rtol=0, atol=1e-5 * (1.0 + np.abs(y).max()))
