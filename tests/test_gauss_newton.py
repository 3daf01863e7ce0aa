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
