"""Known answers for the Levenberg-Marquardt algebra: implicit Jacobian products vs autograd, and
the sample-space step vs the textbook weight-space solve."""

from __future__ import annotations

import pytest
import torch
from torch.func import jacrev

from cpd_viewer.model import lm
from cpd_viewer.model.net import Params, forward, init_params


def _problem(N: int, p: int, n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(N, p, generator=g, dtype=torch.float64)
    y = torch.randn(N, generator=g, dtype=torch.float64)
    params = init_params(n, p, g)
    # move away from the symmetric init so every block of J matters
    params = Params(params.W1 * 2, params.b1, params.W2 * 3, torch.tensor(0.3, dtype=torch.float64))
    w = torch.rand(N, generator=g, dtype=torch.float64) * 2 + 0.1  # sample weights
    return X, y, params, w


def _autograd_jacobian(params: Params, X: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """(N, P) d (s * out) / d theta by torch.func.jacrev: the independent reference."""
    n, p = params.n_hidden, params.n_features

    def f(theta: torch.Tensor) -> torch.Tensor:
        return s * forward(Params.from_flat(theta, n, p), X)

    return jacrev(f)(params.flat())


@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize(("N", "p", "n"), [(7, 5, 3), (40, 4, 2)])  # P > N and P < N
def test_jacobian_products_match_autograd(weighted: bool, N: int, p: int, n: int) -> None:
    X, _, params, w = _problem(N, p, n)
    s = torch.sqrt(w) if weighted else torch.ones(N, dtype=torch.float64)
    J = _autograd_jacobian(params, X, s)
    lin = lm.linearise(params, X, s if weighted else None)
    assert J.shape == (N, params.n_params) == (N, n * p + 2 * n + 1)
    torch.testing.assert_close(lm.explicit_jacobian(lin, X), J, rtol=1e-12, atol=1e-12)
    # J J^T = (K + 1) o (G G^T) + H H^T + s s^T, without forming J
    torch.testing.assert_close(lm.jjt(lin, lm.input_gram(X)), J @ J.T, rtol=1e-12, atol=1e-12)
    v = torch.randn(N, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    torch.testing.assert_close(lm.jt_vec(lin, X, v), J.T @ v, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(lm.j_vec_theta(lin, params), J @ params.flat(), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("lam", [0.0, 0.7])
@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize(("N", "p", "n"), [(9, 6, 3), (30, 3, 2)])
@pytest.mark.parametrize("mu", [1e-2, 10.0])
def test_sample_space_step_equals_weight_space_step(
    lam: float, weighted: bool, N: int, p: int, n: int, mu: float
) -> None:
    X, y, params, w = _problem(N, p, n, seed=3)
    s = torch.sqrt(w) if weighted else torch.ones(N, dtype=torch.float64)
    J = _autograd_jacobian(params, X, s)
    r = s * (forward(params, X) - y)
    theta = params.flat()
    P = params.n_params
    # textbook weight-space LM step of |r|^2 + lam |theta|^2: (J^T J + (mu + lam) I) delta = -(J^T r + lam theta)
    expected = torch.linalg.solve(J.T @ J + (mu + lam) * torch.eye(P, dtype=torch.float64), -(J.T @ r + lam * theta))
    lin = lm.linearise(params, X, s if weighted else None)
    K1 = lm.input_gram(X)
    JJt = lm.jjt(lin, K1)
    JJt_before = JJt.clone()
    for method in ("cholesky", "lanczos"):
        got = lm.lm_step_sample_space(lin, X, K1, r, params, mu, lam, JJt=JJt, method=method)
        assert got is not None
        torch.testing.assert_close(got, expected, rtol=1e-8, atol=1e-10)
        assert torch.equal(JJt, JJt_before)  # the diagonal shift is undone exactly
    got_w = lm.lm_step_weight_space(lm.explicit_jacobian(lin, X), r, theta, mu, lam)
    assert got_w is not None
    torch.testing.assert_close(got_w, expected, rtol=1e-8, atol=1e-10)


def test_mu_unweighted_step_is_matlab_form() -> None:
    """delta = J^T (J J^T + mu I)^-1 e with e = y - out, literally."""
    X, y, params, _ = _problem(8, 5, 3, seed=5)
    J = _autograd_jacobian(params, X, torch.ones(8, dtype=torch.float64))
    e = y - forward(params, X)
    mu = 10.0
    expected = J.T @ torch.linalg.solve(J @ J.T + mu * torch.eye(8, dtype=torch.float64), e)
    lin = lm.linearise(params, X)
    got = lm.lm_step_sample_space(lin, X, lm.input_gram(X), -e, params, mu)
    torch.testing.assert_close(got, expected, rtol=1e-9, atol=1e-12)


def test_failed_cholesky_returns_none() -> None:
    X, y, params, _ = _problem(6, 4, 2)
    lin = lm.linearise(params, X)
    r = forward(params, X) - y
    assert lm.lm_step_sample_space(lin, X, lm.input_gram(X), r, params, mu=-1e6) is None


def test_shifted_lanczos_solves_every_shift_from_one_basis() -> None:
    g = torch.Generator().manual_seed(2)
    # CPD-like spectrum: a few large eigenvalues over a tiny bulk
    Q, _ = torch.linalg.qr(torch.randn(300, 300, generator=g, dtype=torch.float64))
    ev = torch.cat(
        [torch.logspace(2, 6, 12, dtype=torch.float64), torch.rand(288, generator=g, dtype=torch.float64) * 5]
    )
    A = (Q * ev) @ Q.T
    b = torch.randn(300, generator=g, dtype=torch.float64)
    solver = lm.ShiftedLanczos(A, b, max_iter=100)
    for c in (1e3, 1e4, 1e2, 10.0):
        x = solver.solve(c)
        assert x is not None
        expected = torch.linalg.solve(A + c * torch.eye(300, dtype=torch.float64), b)
        assert float((x - expected).norm() / expected.norm()) < 1e-10
    assert solver.n_iter < 60  # far fewer matvecs than N
    assert lm.ShiftedLanczos(A, b, max_iter=3).solve(10.0) is None  # not converged: caller falls back


def test_lanczos_fallback_to_cholesky_gives_the_same_step(monkeypatch: pytest.MonkeyPatch) -> None:
    X, y, params, _ = _problem(12, 6, 3, seed=8)
    lin = lm.linearise(params, X)
    r = forward(params, X) - y
    K1 = lm.input_gram(X)
    direct = lm.SampleSpaceSystem(lin, X, K1, r, params, method="cholesky")
    monkeypatch.setattr(lm.ShiftedLanczos, "solve", lambda self, c: None)
    fallback = lm.SampleSpaceSystem(lin, X, K1, r, params, method="lanczos")
    torch.testing.assert_close(fallback.step(0.5), direct.step(0.5), rtol=0, atol=0)
    assert fallback.n_cholesky == 1 and direct.n_cholesky == 1


@pytest.mark.parametrize("lam", [0.0, 0.3])
def test_gradient_norm_from_the_sample_space_matrix(lam: float) -> None:
    X, y, params, w = _problem(10, 5, 3, seed=4)
    s = torch.sqrt(w)
    J = _autograd_jacobian(params, X, s)
    r = s * (forward(params, X) - y)
    lin = lm.linearise(params, X, s)
    system = lm.SampleSpaceSystem(lin, X, lm.input_gram(X), r, params, lam)
    expected = float((J.T @ r + lam * params.flat()).norm())
    assert system.grad_norm() == pytest.approx(expected, rel=1e-10)
