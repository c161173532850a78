r"""Levenberg-Marquardt for the 2-layer net, with the damped step solved in sample space.

Residuals ``r = out(theta) - y`` (N,), optionally scaled per sample by ``s = sqrt(weight)`` so that
the objective is ``sum_i w_i r_i^2 + lam * |theta|^2``. ``J`` (N, P) is the Jacobian of the scaled
residuals wrt the flat parameters (layout in ``net``). Per sample ``i`` (before scaling by s_i):

    d out / d W2_j    = h_ij
    d out / d b2      = 1
    d out / d b1_j    = G_ij           G_ij = W2_j h_ij (1 - h_ij)
    d out / d W1[j,k] = G_ij x_ik

so, with ``K = X X^T`` (constant during training: ``input_gram`` computes ``K + 1`` once),

    (J J^T)_il = s_i s_l [ K_il (G G^T)_il + (G G^T)_il + (H H^T)_il + 1 ]
               = s_i s_l [ (K_il + 1) (G G^T)_il + (H H^T)_il + 1 ]

and ``J^T v`` is ``W1: (G^T diag(s v) X), b1: G^T (s v), W2: H^T (s v), b2: s . v``. Neither needs J
(N x P, P = n*p + 2n + 1 ~ 40k): an iteration costs O(N^2 (p + n)) once for K, then O(N^2 n + N n p)
plus one N x N Cholesky per damping trial, instead of O(N P^2) for the weight-space system.

The damped Gauss-Newton step of ``sum w r^2 + lam |theta|^2`` with damping ``mu`` is

    delta = -(J^T J + c I)^-1 (J^T r + lam theta),   c = mu + lam,

and by the push-through identity ``(J^T J + c I)^-1 J^T = J^T (J J^T + c I)^-1`` (plus Woodbury for
the ``theta`` term),

    delta = -J^T (J J^T + c I)^-1 (r - (lam / c) J theta) - (lam / c) theta,

exactly (``lam = 0`` gives the MATLAB ``trainlm`` step ``J^T (J J^T + mu I)^-1 e`` with ``e = -r``).
``J theta`` is ``s_i (sum_j G_ij a_ij + h_i . W2 + b2)`` with ``a = X W1^T + b1`` the pre-activations.
"""

from __future__ import annotations

from dataclasses import dataclass

import scipy.linalg
import torch

from cpd_viewer.model.net import Params


@dataclass(frozen=True)
class LinearisedNet:
    """Everything about the net at one ``theta`` that the LM step needs (all (N, n) or (N,))."""

    A: torch.Tensor
    """(N, n) pre-activations ``X W1^T + b1``."""
    H: torch.Tensor
    """(N, n) hidden activations."""
    G: torch.Tensor
    """(N, n) ``W2_j h_ij (1 - h_ij)``, times s_i when scaled."""
    Hs: torch.Tensor
    """(N, n) ``H`` times s_i."""
    s: torch.Tensor
    """(N,) per-sample residual scale ``sqrt(weight)`` (ones when unweighted)."""
    out: torch.Tensor
    """(N,) net outputs (unscaled)."""


def linearise(params: Params, X: torch.Tensor, s: torch.Tensor | None = None) -> LinearisedNet:
    """Forward pass keeping what the Jacobian products need. ``X`` (N, p) standardised inputs."""
    A = X @ params.W1.T + params.b1
    H = torch.sigmoid(A)
    out = H @ params.W2 + params.b2
    if s is None:
        s = torch.ones(len(X), dtype=X.dtype)
    G = (H * (1 - H) * params.W2) * s[:, None]
    return LinearisedNet(A=A, H=H, G=G, Hs=H * s[:, None], s=s, out=out)


def explicit_jacobian(lin: LinearisedNet, X: torch.Tensor) -> torch.Tensor:
    """(N, P) Jacobian of the (scaled) outputs wrt the flat parameters. Memory N*P: small nets only."""
    N, n = lin.G.shape
    dW1 = (lin.G[:, :, None] * X[:, None, :]).reshape(N, -1)
    return torch.cat([dW1, lin.G, lin.Hs, lin.s[:, None]], dim=1)


def input_gram(X: torch.Tensor) -> torch.Tensor:
    """(N, N) ``K1 = X X^T + 1`` of standardised inputs (N, p): constant while training, so once per fit."""
    K1 = X @ X.T
    K1 += 1.0
    return K1


def jjt(lin: LinearisedNet, K1: torch.Tensor) -> torch.Tensor:
    """(N, N) ``J J^T`` without forming J; ``K1 = input_gram(X)`` of the same X.

    ``J J^T = (K + 1) o (G G^T) + H H^T + s s^T`` (``o`` elementwise; G and H carry the row scale s):
    the W1 and b1 blocks give ``K o GG^T`` and ``GG^T``, the W2 block ``HH^T``, b2 ``s s^T``.
    """
    out = K1 * (lin.G @ lin.G.T)
    Hc = torch.cat([lin.Hs, lin.s[:, None]], dim=1)
    out.addmm_(Hc, Hc.T)
    return out


def jt_vec(lin: LinearisedNet, X: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(P,) ``J^T v`` for ``v`` (N,), without forming J."""
    dW1 = (lin.G * v[:, None]).T @ X
    return torch.cat([dW1.reshape(-1), lin.G.T @ v, lin.Hs.T @ v, (lin.s @ v).reshape(1)])


def j_vec_theta(lin: LinearisedNet, params: Params) -> torch.Tensor:
    """(N,) ``J theta`` at the linearisation point (needed for the weight-decay term)."""
    return (lin.G * lin.A).sum(dim=1) + lin.s * (lin.H @ params.W2 + params.b2)


def lm_step_sample_space(
    lin: LinearisedNet,
    X: torch.Tensor,
    K1: torch.Tensor,
    r: torch.Tensor,
    params: Params,
    mu: float,
    lam: float = 0.0,
    JJt: torch.Tensor | None = None,
) -> torch.Tensor | None:
    """Damped step ``delta`` (P,) solved as an N x N system; None when the Cholesky fails.

    Args:
        lin: ``linearise(params, X, s)``.
        X: (N, p) standardised inputs.
        K1: (N, N) ``input_gram(X)``.
        r: (N,) scaled residuals ``s * (out - y)``.
        params: the current weights (for the weight-decay term).
        mu: damping (> 0).
        lam: L2 penalty on all parameters (objective ``|r|^2 + lam |theta|^2``).
        JJt: ``jjt(lin, K1)`` when already computed, reused across damping trials. Its diagonal
            is shifted in place for the factorisation and restored exactly afterwards.
    """
    if JJt is None:
        JJt = jjt(lin, K1)
    c = mu + lam
    diag = JJt.diagonal()
    saved = diag.clone()
    diag.add_(c)
    try:
        L, info = torch.linalg.cholesky_ex(JJt)
    finally:
        diag.copy_(saved)
    if int(info) != 0:
        return None
    rhs = r if lam == 0 else r - (lam / c) * j_vec_theta(lin, params)
    u = _cholesky_solve_vec(L, rhs)
    delta = -jt_vec(lin, X, u)
    if lam != 0:
        delta -= (lam / c) * params.flat()
    return delta


def lm_step_weight_space(
    J: torch.Tensor, r: torch.Tensor, theta: torch.Tensor, mu: float, lam: float = 0.0
) -> torch.Tensor | None:
    """The same step from the P x P system ``(J^T J + (mu + lam) I) delta = -(J^T r + lam theta)``.

    Cheaper than the sample-space form when P < N (small nets, or p below the sample count).
    Returns None when the Cholesky fails.
    """
    M = J.T @ J
    M.diagonal().add_(mu + lam)
    L, info = torch.linalg.cholesky_ex(M)
    if int(info) != 0:
        return None
    g = J.T @ r
    if lam != 0:
        g = g + lam * theta
    return -_cholesky_solve_vec(L, g)


def _cholesky_solve_vec(L: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Solve ``L L^T u = b`` for one vector ``b`` (N,), ``L`` (N, N) lower, float64 on the CPU.

    scipy's triangular solves on zero-copy numpy views: measured 3-8 ms for N = 2646, where
    torch's multi-threaded ``solve_triangular`` / ``cholesky_solve`` took 20 ms idle and up to 1 s
    when another process shared the two cores (fine-grained threads waiting on each other).
    """
    Ln = L.numpy()
    z = scipy.linalg.solve_triangular(Ln, b.numpy(), lower=True, check_finite=False)
    u = scipy.linalg.solve_triangular(Ln, z, lower=True, trans="T", check_finite=False)
    return torch.from_numpy(u)
