"""A small smooth regression problem with fastener-like groups, shared by the model tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest


@dataclass(frozen=True)
class Problem:
    X: np.ndarray  # (N, p) training features
    y: np.ndarray  # (N,) degrees
    groups: np.ndarray  # (N,) "fastener" ids, 20 samples each
    X_test: np.ndarray  # held-out features, same distribution
    y_test: np.ndarray  # noise-free truth (degrees)


def truth_deg(X: np.ndarray) -> np.ndarray:
    """A smooth angle in 0..270-ish degrees of three of the features."""
    return 135.0 + 60.0 * np.tanh(X[:, 0] + 0.5 * X[:, 1]) + 20.0 * X[:, 2]


def make_problem(seed: int = 0, n: int = 400, p: int = 8, noise_deg: float = 2.0) -> Problem:
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, p))
    y = truth_deg(X) + rng.normal(0.0, noise_deg, n)
    groups = np.repeat(np.arange(n // 20), 20)
    X_test = rng.normal(size=(500, p))
    return Problem(X, y, groups, X_test, truth_deg(X_test))


@pytest.fixture(scope="session")
def problem() -> Problem:
    return make_problem()


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


@pytest.fixture(scope="package", autouse=True)
def _one_torch_thread():
    """Small problems gain nothing from threads and lose badly to them on a busy 2-core machine."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
