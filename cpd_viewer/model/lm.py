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
(N x P, P = n*p + 2n + 1 ~ 40k): K costs O(N^2 p) once per fit, then an epoch O(N^2 n + N n p) plus
the N x N solve (a few Lanczos matvecs for all damping trials, ``ShiftedLanczos``, or an N^3/3
Cholesky per trial), instead of O(N P^2 + P^3) for the weight-space system.

The damped Gauss-Newton step of ``sum w r^2 + lam |theta|^2`` with damping ``mu`` is

    delta = -(J^T J + c I)^-1 (J^T r + lam theta),   c = mu + lam,

and by the push-through identity ``(J^T J + c I)^-1 J^T = J^T (J J^T + c I)^-1`` (plus Woodbury for
the ``theta`` term),

    delta = -J^T (J J^T + c I)^-1 (r - (lam / c) J theta) - (lam / c) theta,

exactly (``lam = 0`` gives the MATLAB ``trainlm`` step ``J^T (J J^T + mu I)^-1 e`` with ``e = -r``).
``J theta`` is ``s_i (sum_j G_ij a_ij + h_i . W2 + b2)`` with ``a = X W1^T + b1`` the pre-activations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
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


def jjt(lin: LinearisedNet, K1: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """(N, N) ``J J^T`` without forming J; ``K1 = input_gram(X)`` of the same X.

    ``J J^T = (K + 1) o (G G^T) + H H^T + s s^T`` (``o`` elementwise; G and H carry the row scale s):
    the W1 and b1 blocks give ``K o GG^T`` and ``GG^T``, the W2 block ``HH^T``, b2 ``s s^T``.
    ``out``: an (N, N) buffer to reuse (saves a fresh 56 MB allocation per epoch at N = 2646).
    """
    out = torch.matmul(lin.G, lin.G.T, out=out)
    out.mul_(K1)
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


class ShiftedLanczos:
    """``(A + c I)^-1 b`` for any shift ``c > 0`` from one Krylov basis (A symmetric PSD, (N, N)).

    Krylov spaces are shift-invariant, so the Lanczos basis of ``(A, b)`` serves every damping the
    LM epoch tries: ``x_c = V_m^T (T_m + c I)^-1 |b| e_1`` with residual norm
    ``beta_m |e_m^T (T_m + c I)^-1 |b| e_1|``, extended until that is below ``tol |b|``. Full
    reorthogonalisation keeps V orthonormal (cost O(m N) per step, small beside the O(N^2) matvec).

    Why it pays here: ``J J^T`` of CPD-like features has a few large eigenvalues (the directions
    that tell fasteners and states apart) and a tiny bulk (repeated scans that differ by noise), so
    with the damping at or above the bulk the solve converges in ~10-25 matvecs (measured 13-21 on
    the bench data, to 1e-12) instead of an N^3/3 Cholesky per trial. ``solve`` returns None when
    it needs more than ``max_iter`` steps (default ``max(20, N // 50)``) or its true residual
    disagrees; the caller then falls back to Cholesky (e.g. p << N, where the bulk is not small).
    """

    def __init__(self, A: torch.Tensor, b: torch.Tensor, *, tol: float = 1e-13, max_iter: int | None = None) -> None:
        self.A = A
        self.b = b
        self.tol = tol
        # Default cap: a matvec reads all of A (memory-bound), a Cholesky costs N^3/3 flops at
        # BLAS-3 speed; N / 50 matvecs is about where the Cholesky of the first trial is cheaper.
        self.max_iter = int(min(max_iter if max_iter is not None else max(20, len(b) // 50), len(b)))
        self.beta0 = float(b.norm())
        self.V = torch.empty(self.max_iter + 1, len(b), dtype=A.dtype)
        self.alpha: list[float] = []
        self.beta: list[float] = []
        self.invariant = False  # the basis spans an invariant subspace: solutions are exact
        self.anorm = 0.0
        if self.beta0 > 0:
            self.V[0] = b / self.beta0

    @property
    def n_iter(self) -> int:
        return len(self.alpha)

    def _extend(self) -> None:
        j = len(self.alpha)
        w = self.A @ self.V[j]
        a = float(self.V[j] @ w)
        w -= a * self.V[j]
        if j > 0:
            w -= self.beta[-1] * self.V[j - 1]
        Vj = self.V[: j + 1]
        for _ in range(2):  # "twice is enough" (Kahan-Parlett)
            w -= Vj.T @ (Vj @ w)
        b = float(w.norm())
        self.alpha.append(a)
        self.beta.append(b)
        self.anorm = max(self.anorm, abs(a) + b + (self.beta[-2] if j > 0 else 0.0))
        if b <= 1e-14 * self.anorm:
            self.invariant = True
        elif j + 1 <= self.max_iter:
            self.V[j + 1] = w / b

    def _coefficients(self, c: float) -> tuple[np.ndarray, float]:
        m = len(self.alpha)
        T = np.diag(np.asarray(self.alpha) + c)
        if m > 1:
            off = np.asarray(self.beta[:-1])
            T += np.diag(off, 1) + np.diag(off, -1)
        rhs = np.zeros(m)
        rhs[0] = self.beta0
        y = np.linalg.solve(T, rhs)
        res = 0.0 if self.invariant else self.beta[-1] * abs(y[-1])
        return y, res

    def solve(self, c: float) -> torch.Tensor | None:
        """(N,) ``(A + c I)^-1 b``, or None when not converged within ``max_iter`` steps."""
        if self.beta0 == 0:
            return torch.zeros_like(self.b)
        if not c > 0:
            return None
        while True:
            if self.alpha:
                y, res = self._coefficients(c)
                if res <= self.tol * self.beta0 or self.invariant:
                    x = self.V[: len(y)].T @ torch.from_numpy(y)
                    true_res = float((self.b - self.A @ x - c * x).norm())
                    return x if true_res <= 1e3 * self.tol * self.beta0 else None
            if self.invariant or len(self.alpha) >= self.max_iter:
                return None
            self._extend()


class SampleSpaceSystem:
    """The LM step at one linearisation for any damping: ``delta(mu)``, solved in sample space.

    Built once per epoch (``J J^T`` and, for Lanczos, the Krylov bases), then ``step(mu)`` for each
    damping trial. ``method='lanczos'`` (``ShiftedLanczos``, falling back to Cholesky when it does
    not converge) or ``'cholesky'`` (one N x N factorisation per trial).
    """

    def __init__(
        self,
        lin: LinearisedNet,
        X: torch.Tensor,
        K1: torch.Tensor,
        r: torch.Tensor,
        params: Params,
        lam: float = 0.0,
        *,
        method: str = "lanczos",
        JJt: torch.Tensor | None = None,
        buffer: torch.Tensor | None = None,
    ) -> None:
        if method not in ("lanczos", "cholesky"):
            raise ValueError(f"method must be 'lanczos' or 'cholesky', got {method!r}")
        self.lin, self.X, self.r, self.params, self.lam, self.method = lin, X, r, params, lam, method
        self.JJt = jjt(lin, K1, out=buffer) if JJt is None else JJt
        self.Jtheta = j_vec_theta(lin, params) if lam != 0 else None
        self.krylov: list[ShiftedLanczos] = []
        if method == "lanczos":
            self.krylov = [ShiftedLanczos(self.JJt, r)]
            if self.Jtheta is not None:
                self.krylov.append(ShiftedLanczos(self.JJt, self.Jtheta))
        self.n_cholesky = 0
        """Trials solved by Cholesky (all of them for 'cholesky'; Lanczos fallbacks otherwise)."""

    def grad_norm(self) -> float:
        """``|J^T r + lam theta|`` from the sample-space matrix: ``r^T (J J^T) r + ...``, no pass over X."""
        sq = float(self.r @ (self.JJt @ self.r))
        if self.lam != 0 and self.Jtheta is not None:  # Jtheta is None exactly when lam == 0
            theta = self.params.flat()
            sq += 2 * self.lam * float(self.Jtheta @ self.r) + self.lam**2 * float(theta @ theta)
        return math.sqrt(max(sq, 0.0))

    def _solve(self, c: float) -> torch.Tensor | None:
        """(N,) ``(J J^T + c I)^-1 (r - (lam / c) J theta)``; None when singular."""
        if self.krylov:
            parts = [k.solve(c) for k in self.krylov]
            solved = [x for x in parts if x is not None]
            if len(solved) == len(parts):
                u = solved[0]
                return u if len(solved) == 1 else u - (self.lam / c) * solved[1]
        self.n_cholesky += 1
        diag = self.JJt.diagonal()
        saved = diag.clone()
        diag.add_(c)
        try:
            L, info = torch.linalg.cholesky_ex(self.JJt)
        finally:
            diag.copy_(saved)  # restored exactly: the next trial shifts the same matrix
        if int(info) != 0:
            return None
        rhs = self.r if self.Jtheta is None else self.r - (self.lam / c) * self.Jtheta
        return _cholesky_solve_vec(L, rhs)

    def step(self, mu: float) -> torch.Tensor | None:
        """(P,) ``delta = -J^T (J J^T + c I)^-1 (r - (lam / c) J theta) - (lam / c) theta``."""
        c = mu + self.lam
        u = self._solve(c)
        if u is None:
            return None
        delta = -jt_vec(self.lin, self.X, u)
        if self.lam != 0:
            delta -= (self.lam / c) * self.params.flat()
        return delta


def lm_step_sample_space(
    lin: LinearisedNet,
    X: torch.Tensor,
    K1: torch.Tensor,
    r: torch.Tensor,
    params: Params,
    mu: float,
    lam: float = 0.0,
    JJt: torch.Tensor | None = None,
    method: str = "cholesky",
) -> torch.Tensor | None:
    """Damped step ``delta`` (P,) solved as an N x N system; None when the system is singular.

    Args:
        lin: ``linearise(params, X, s)``.
        X: (N, p) standardised inputs.
        K1: (N, N) ``input_gram(X)``.
        r: (N,) scaled residuals ``s * (out - y)``.
        params: the current weights (for the weight-decay term).
        mu: damping (> 0).
        lam: L2 penalty on all parameters (objective ``|r|^2 + lam |theta|^2``).
        JJt: ``jjt(lin, K1)`` when already computed (left unchanged).
        method: 'cholesky' or 'lanczos' (see ``SampleSpaceSystem``).
    """
    return SampleSpaceSystem(lin, X, K1, r, params, lam, method=method, JJt=JJt).step(mu)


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
