"""The paper's two-layer net, its parameters as one flat vector, scalers, and numpy inference.

The net maps a standardised feature vector ``z = (x - mean) / std`` (p,) to a standardised angle:

    h = sigmoid(W1 @ z + b1)        W1 (n, p), b1 (n,)   n sigmoid hidden units
    out = W2 @ h + b2               W2 (n,),   b2 ()     one linear output

and the angle in degrees is ``out * y_std + y_mean``. The flat parameter vector ``theta`` used by
the Levenberg-Marquardt code is laid out ``[W1.ravel() (row-major, n*p), b1 (n), W2 (n), b2 (1)]``,
so P = n*p + 2n + 1.

For inference the scalers are folded into the weights (``FoldedNet``): one (n, p) matrix-vector
product, n sigmoids and a dot product, all in numpy (no torch dispatch overhead).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Params:
    """Weights of the 2-layer net (torch tensors, same dtype and device)."""

    W1: torch.Tensor
    """(n, p) input-to-hidden weights."""
    b1: torch.Tensor
    """(n,) hidden biases."""
    W2: torch.Tensor
    """(n,) hidden-to-output weights."""
    b2: torch.Tensor
    """() output bias."""

    @property
    def n_hidden(self) -> int:
        return int(self.W1.shape[0])

    @property
    def n_features(self) -> int:
        return int(self.W1.shape[1])

    @property
    def n_params(self) -> int:
        """P = n*p + 2n + 1."""
        n, p = self.W1.shape
        return int(n * p + 2 * n + 1)

    def flat(self) -> torch.Tensor:
        """(P,) ``[W1.ravel(), b1, W2, b2]``."""
        return torch.cat([self.W1.reshape(-1), self.b1, self.W2, self.b2.reshape(1)])

    @staticmethod
    def from_flat(theta: torch.Tensor, n_hidden: int, n_features: int) -> Params:
        """Inverse of ``flat`` (views into ``theta``)."""
        n, p = n_hidden, n_features
        if theta.shape != (n * p + 2 * n + 1,):
            raise ValueError(f"theta must have shape ({n * p + 2 * n + 1},), got {tuple(theta.shape)}")
        W1 = theta[: n * p].reshape(n, p)
        b1 = theta[n * p : n * p + n]
        W2 = theta[n * p + n : n * p + 2 * n]
        b2 = theta[-1]
        return Params(W1, b1, W2, b2)

    def clone(self) -> Params:
        return Params(
            self.W1.detach().clone(), self.b1.detach().clone(), self.W2.detach().clone(), self.b2.detach().clone()
        )

    def numpy(self) -> dict[str, FloatArray]:
        """Float64 numpy copies keyed ``W1, b1, W2, b2``."""
        return {k: getattr(self, k).detach().to(torch.float64).cpu().numpy().copy() for k in ("W1", "b1", "W2", "b2")}


def init_params(
    n_hidden: int, n_features: int, generator: torch.Generator, dtype: torch.dtype = torch.float64
) -> Params:
    """Random initial weights for standardised inputs, deterministic from ``generator``.

    ``W1 ~ U(-a, a)`` with ``a = sqrt(3 / p)``, so each pre-activation has unit variance for
    standardised inputs whatever their correlation; ``b1 ~ U(-1, 1)`` spreads the sigmoids;
    ``W2 ~ U(-1/sqrt(n), 1/sqrt(n))``; ``b2 = 0``.
    """
    n, p = n_hidden, n_features
    a = (3.0 / p) ** 0.5
    W1 = (torch.rand(n, p, generator=generator, dtype=dtype) * 2 - 1) * a
    b1 = torch.rand(n, generator=generator, dtype=dtype) * 2 - 1
    W2 = (torch.rand(n, generator=generator, dtype=dtype) * 2 - 1) / n**0.5
    b2 = torch.zeros((), dtype=dtype)
    return Params(W1, b1, W2, b2)


class MLP(torch.nn.Module):
    """``torch.nn`` form of the net, used by the L-BFGS / Adam trainers and the torch predict path.

    Input (N, p) standardised features, output (N,) standardised angle.
    """

    def __init__(self, params: Params) -> None:
        super().__init__()
        self.W1 = torch.nn.Parameter(params.W1.detach().clone())
        self.b1 = torch.nn.Parameter(params.b1.detach().clone())
        self.W2 = torch.nn.Parameter(params.W2.detach().clone())
        self.b2 = torch.nn.Parameter(params.b2.detach().clone())

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return forward(self.params(), z)

    def params(self) -> Params:
        return Params(self.W1, self.b1, self.W2, self.b2)


def forward(params: Params, z: torch.Tensor) -> torch.Tensor:
    """(N, p) standardised inputs -> (N,) standardised outputs."""
    h = torch.sigmoid(z @ params.W1.T + params.b1)
    return h @ params.W2 + params.b2


@dataclass(frozen=True)
class Scaler:
    """Per-feature standardisation ``(x - mean) / std``; features with (near) zero spread get std 1."""

    mean: FloatArray
    """(p,) feature means, feature units (mm for CPD distances)."""
    std: FloatArray
    """(p,) feature standard deviations (> 0)."""

    @staticmethod
    def fit(X: FloatArray, weights: FloatArray | None = None) -> Scaler:
        """Weighted mean / std over the rows of ``X`` (N, p); ``weights`` (N,) >= 0 or None."""
        if weights is None:
            mean = X.mean(axis=0)
            var = X.var(axis=0)
        else:
            w = weights / weights.sum()
            mean = w @ X
            var = w @ (X - mean) ** 2
        std = np.sqrt(var)
        # Guard: a constant feature (std 0, or at rounding level relative to its magnitude) is only
        # centred, so it cannot blow up on a scan where it happens to move.
        tiny = std <= 1e-12 * np.maximum(1.0, np.abs(mean))
        std = np.where(tiny, 1.0, std)
        return Scaler(mean.astype(np.float64), std.astype(np.float64))

    def transform(self, X: FloatArray) -> FloatArray:
        return (X - self.mean) / self.std


@dataclass(frozen=True)
class FoldedNet:
    """Scalers folded into the weights: ``angle_deg = W2f @ sigmoid(W1f @ x + b1f) + b2f``.

    Stacks ``m`` nets (an ensemble) so that one (m*n, p) matrix product predicts all members.
    """

    W1f: FloatArray
    """(m*n, p) input weights divided by the feature std."""
    b1f: FloatArray
    """(m*n,) hidden biases with the feature means folded in."""
    W2f: FloatArray
    """(m, n) output weights times the target std."""
    b2f: FloatArray
    """(m,) output biases with the target scaler folded in (degrees)."""

    @staticmethod
    def build(members: list[tuple[dict[str, FloatArray], Scaler, float, float]]) -> FoldedNet:
        """From ``(weights, x_scaler, y_mean, y_std)`` per member."""
        W1s, b1s, W2s, b2s = [], [], [], []
        for w, xs, y_mean, y_std in members:
            W1f = w["W1"] / xs.std[None, :]
            W1s.append(W1f)
            b1s.append(w["b1"] - W1f @ xs.mean)
            W2s.append(w["W2"] * y_std)
            b2s.append(float(w["b2"]) * y_std + y_mean)
        return FoldedNet(
            np.ascontiguousarray(np.concatenate(W1s, axis=0)),
            np.concatenate(b1s),
            np.stack(W2s),
            np.asarray(b2s, dtype=np.float64),
        )

    def members_predict(self, X: FloatArray) -> FloatArray:
        """(N, p) raw features -> (N, m) angles in degrees, one column per member."""
        m, n = self.W2f.shape
        a = X @ self.W1f.T
        a += self.b1f
        # sigmoid(a) = (1 + tanh(a / 2)) / 2: no overflow warnings for large |a|
        a *= 0.5
        np.tanh(a, out=a)
        a += 1.0
        a *= 0.5
        return np.einsum("imn,mn->im", a.reshape(len(X), m, n), self.W2f) + self.b2f
