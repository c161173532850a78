"""``AngleRegressor``: the paper's net (p inputs, n sigmoid units, one linear output), sklearn-style.

Its fitted state is public: ``state_dict()`` gives the tensors (weights and scalers) and
``load_state_dict(state)`` sets them, so model files (``persist``) and ensembles never reach
into private methods. Units: ``estimator``'s module docstring.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import torch

from cpd_viewer.model import trainers
from cpd_viewer.model.estimator import (
    DEFAULT_MAX_ITER,
    DEFAULT_PATIENCE,
    DEG_PER_STATE,
    TRAINERS,
    _as_features,
    _Estimator,
    _split,
    _torch_threads,
    _training_set_id,
    angle_to_state,
    angle_to_travel_mm,
)
from cpd_viewer.model.net import MLP, FoldedNet, Params, Scaler, init_params
from cpd_viewer.model.trainers import Callback, FitData

STATE_KEYS = ("W1", "b1", "W2", "b2", "x_mean", "x_std", "y_mean", "y_std")
"""The tensors of ``AngleRegressor.state_dict()``."""


class AngleRegressor(_Estimator):
    """The paper's net: p inputs, ``n_hidden`` sigmoid units, one linear output (bolt angle, deg).

    ``__init__`` only stores hyperparameters; ``fit`` validates them and trains from scratch.
    Inputs and target are standardised inside (statistics of the fit part). Training is
    deterministic given ``seed`` and the machine's thread count.

    Args:
        n_hidden: hidden sigmoid units (the paper's n).
        trainer: 'lm' (Levenberg-Marquardt, the paper's), 'lbfgs' or 'adam'.
        max_iter: epoch limit; None takes ``DEFAULT_MAX_ITER[trainer]``.
        validation_fraction: share of the samples held out for early stopping (whole groups when
            ``fit`` gets ``groups``); 0 disables early stopping.
        patience: epochs without a new best validation loss before stopping; None takes
            ``DEFAULT_PATIENCE[trainer]`` (6 for LM, MATLAB's ``max_fail``).
        weight_decay: L2 penalty on all parameters, added to the mean-squared standardised error.
        mu0: initial LM damping (10 generalised best here; MATLAB's 1e-3 overfitted).
        mu_dec: LM damping factor after an accepted step.
        mu_inc: LM damping factor after a rejected step.
        mu_max: LM stops when the damping exceeds this.
        min_grad: LM stops when the objective's gradient norm falls below this.
        lm_space: 'auto' (sample space when N <= P), 'sample' or 'weight': where the LM step is solved.
        lm_solver: how the N x N sample-space system is solved: 'lanczos' (one shift-invariant
            Krylov basis per epoch serves every damping trial, converged to 1e-13; falls back to
            Cholesky when it does not converge) or 'cholesky' (one factorisation per trial). The
            steps agree to rounding; Lanczos was ~3x cheaper per epoch on the bench data.
        lbfgs_history: L-BFGS memory (pairs).
        lr: Adam initial learning rate (cosine-annealed to lr / 100 over ``max_iter`` epochs).
        batch_size: Adam mini-batch size.
        num_threads: torch intra-op threads while fitting (set for the duration of ``fit``, then
            restored; process-wide, like ``threadpoolctl``); None keeps torch's setting. One by
            default: with another process on the 2 cores, 2-thread fits on the bench data took
            2-15x longer than 1-thread ones (many small or memory-bound operations, each waiting
            for a descheduled thread); pass 2 on a dedicated machine. BLAS results can depend on
            the thread count, so keep it fixed for bitwise reproducibility.
        seed: seeds the weight init, the validation split and Adam's shuffling.
    """

    def __init__(
        self,
        n_hidden: int = 10,
        trainer: Literal["lm", "lbfgs", "adam"] = "lm",
        *,
        max_iter: int | None = None,
        validation_fraction: float = 0.15,
        patience: int | None = None,
        weight_decay: float = 0.0,
        mu0: float = 10.0,
        mu_dec: float = 0.1,
        mu_inc: float = 10.0,
        mu_max: float = 1e10,
        min_grad: float = 1e-7,
        lm_space: Literal["auto", "sample", "weight"] = "auto",
        lm_solver: Literal["lanczos", "cholesky"] = "lanczos",
        lbfgs_history: int = 50,
        lr: float = 1e-3,
        batch_size: int = 64,
        num_threads: int | None = 1,
        seed: int = 0,
    ) -> None:
        self.n_hidden = n_hidden
        self.trainer = trainer
        self.max_iter = max_iter
        self.validation_fraction = validation_fraction
        self.patience = patience
        self.weight_decay = weight_decay
        self.mu0 = mu0
        self.mu_dec = mu_dec
        self.mu_inc = mu_inc
        self.mu_max = mu_max
        self.min_grad = min_grad
        self.lm_space = lm_space
        self.lm_solver = lm_solver
        self.lbfgs_history = lbfgs_history
        self.lr = lr
        self.batch_size = batch_size
        self.num_threads = num_threads
        self.seed = seed

    # -- fit ---------------------------------------------------------------------------------
    def _check_params(self) -> None:
        if self.trainer not in TRAINERS:
            raise ValueError(f"trainer must be one of {TRAINERS}, got {self.trainer!r}")
        if not (isinstance(self.n_hidden, (int, np.integer)) and self.n_hidden >= 1):
            raise ValueError(f"n_hidden must be an int >= 1, got {self.n_hidden!r}")
        if self.max_iter is not None and not (isinstance(self.max_iter, (int, np.integer)) and self.max_iter >= 1):
            raise ValueError(f"max_iter must be None or an int >= 1, got {self.max_iter!r}")
        if not 0 <= self.validation_fraction < 1:
            raise ValueError(f"validation_fraction must be in [0, 1), got {self.validation_fraction}")
        if self.patience is not None and not (isinstance(self.patience, (int, np.integer)) and self.patience >= 1):
            raise ValueError(f"patience must be None or an int >= 1, got {self.patience!r}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay}")
        if not (self.mu0 > 0 and 0 < self.mu_dec < 1 < self.mu_inc and self.mu_max >= self.mu0):
            raise ValueError(
                f"LM damping needs mu0 > 0, 0 < mu_dec < 1 < mu_inc, mu_max >= mu0; got "
                f"mu0={self.mu0}, mu_dec={self.mu_dec}, mu_inc={self.mu_inc}, mu_max={self.mu_max}"
            )
        if self.lm_space not in ("auto", "sample", "weight"):
            raise ValueError(f"lm_space must be 'auto', 'sample' or 'weight', got {self.lm_space!r}")
        if self.lm_solver not in ("lanczos", "cholesky"):
            raise ValueError(f"lm_solver must be 'lanczos' or 'cholesky', got {self.lm_solver!r}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not (isinstance(self.batch_size, (int, np.integer)) and self.batch_size >= 1):
            raise ValueError(f"batch_size must be an int >= 1, got {self.batch_size!r}")
        if not (isinstance(self.lbfgs_history, (int, np.integer)) and self.lbfgs_history >= 1):
            raise ValueError(f"lbfgs_history must be an int >= 1, got {self.lbfgs_history!r}")
        if self.num_threads is not None and not (
            isinstance(self.num_threads, (int, np.integer)) and self.num_threads >= 1
        ):
            raise ValueError(f"num_threads must be None or an int >= 1, got {self.num_threads!r}")

    def fit(
        self,
        X: npt.ArrayLike,
        y: npt.ArrayLike,
        *,
        groups: npt.ArrayLike | None = None,
        sample_weight: npt.ArrayLike | None = None,
        callback: Callback | None = None,
    ) -> AngleRegressor:
        """Train from scratch.

        Args:
            X: (N, p) features (the pipeline's sorted projection distances, mm).
            y: (N,) bolt angles in degrees.
            groups: (N,) fastener ids; the validation part then holds whole fasteners, unseen in
                training (with fewer than ``MIN_VALIDATION_GROUPS`` fasteners: a share of each
                fastener's scans, so every fastener trains). Without it the split is by sample.
            sample_weight: (N,) non-negative weights (e.g. bootstrap counts); None = all 1.
            callback: called with a ``TrainInfo`` after every epoch; returning False (or raising
                ``TrainingCancelled``) cancels: fit raises ``TrainingCancelled`` and the
                estimator is left unfitted.

        Returns:
            self, with ``net_``, ``mean_``, ``std_``, ``y_mean_``, ``y_std_``, ``weights_``,
            ``n_features_in_``, ``n_iter_``, ``best_iter_``, ``stop_reason_``, ``history_``,
            ``train_index_``, ``val_index_``, ``metrics_``, ``training_set_id_``.

        Raises:
            ValueError: bad hyperparameters or data (shapes, NaN, lengths, weights).
            TrainingCancelled: the callback asked to stop.
        """
        self._reset()
        self._check_params()
        t0 = time.perf_counter()
        Xa, _ = _as_features(X, "X")
        ya = np.asarray(y, dtype=np.float64)
        if ya.ndim != 1:
            raise ValueError(f"y must have shape (N,), got {ya.shape}")
        if len(Xa) != len(ya):
            raise ValueError(f"X has {len(Xa)} samples but y has {len(ya)}")
        if len(Xa) < 2:
            raise ValueError(f"need at least 2 samples to fit, got {len(Xa)}")
        if not np.isfinite(ya).all():
            raise ValueError("y contains NaN or inf")
        ga = None
        if groups is not None:
            ga = np.asarray(groups)
            if ga.shape != (len(Xa),):
                raise ValueError(f"groups must have shape ({len(Xa)},), got {ga.shape}")
        wa = None
        if sample_weight is not None:
            wa = np.asarray(sample_weight, dtype=np.float64)
            if wa.shape != (len(Xa),):
                raise ValueError(f"sample_weight must have shape ({len(Xa)},), got {wa.shape}")
            if not (np.isfinite(wa).all() and (wa >= 0).all() and wa.sum() > 0):
                raise ValueError("sample_weight must be finite, >= 0 and not all 0")

        rng = np.random.default_rng(self.seed)
        train_idx, val_idx = _split(len(Xa), ga, self.validation_fraction, rng)
        wt = None if wa is None else wa[train_idx]
        if wt is not None and wt.sum() <= 0:
            raise ValueError("the fit part has zero total sample_weight")
        x_scaler = Scaler.fit(Xa[train_idx], wt)
        y_scaler = Scaler.fit(ya[train_idx, None], wt)
        y_mean, y_std = float(y_scaler.mean[0]), float(y_scaler.std[0])

        def tensors(idx: npt.NDArray[np.int64]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
            Xs = torch.from_numpy(x_scaler.transform(Xa[idx]))
            ys = torch.from_numpy((ya[idx] - y_mean) / y_std)
            ws = None if wa is None else torch.from_numpy(wa[idx].copy())
            return Xs, ys, ws

        Xt, yt, wtt = tensors(train_idx)
        has_val = len(val_idx) > 0 and (wa is None or wa[val_idx].sum() > 0)
        Xv, yv, wv = tensors(val_idx) if has_val else (None, None, None)
        data = FitData(Xt, yt, wtt, Xv, yv, wv, y_std)

        gen = torch.Generator().manual_seed(int(self.seed))
        params0 = init_params(int(self.n_hidden), Xa.shape[1], gen)
        with _torch_threads(self.num_threads):
            result = self._train(params0, data, callback, gen)
        self._set_fitted(result.params, x_scaler, y_mean, y_std)
        self.n_iter_ = result.n_iter
        self.best_iter_ = result.best_iter
        self.stop_reason_ = result.stop_reason
        self.history_ = result.history
        self.train_index_ = train_idx
        self.val_index_ = val_idx if has_val else val_idx[:0]
        self.training_set_id_ = _training_set_id(Xa, ya, ga, wa)
        self.fit_time_s_ = time.perf_counter() - t0
        self.metrics_ = {
            "train_rmse_deg": math.sqrt(result.train_loss) * y_std,
            "val_rmse_deg": None if result.val_loss is None else math.sqrt(result.val_loss) * y_std,
            "n_train": int(len(train_idx)),
            "n_val": int(len(self.val_index_)),
            "n_val_groups": None if ga is None or not has_val else int(len(np.unique(ga[val_idx]))),
            "grouped_validation": bool(
                ga is not None and has_val and not set(np.unique(ga[val_idx])) & set(np.unique(ga[train_idx]))
            ),
            "n_iter": result.n_iter,
            "best_iter": result.best_iter,
            "stop_reason": result.stop_reason,
            "fit_time_s": self.fit_time_s_,
        }
        return self

    def _train(
        self, params0: Params, data: FitData, callback: Callback | None, gen: torch.Generator
    ) -> trainers.TrainResult:
        max_epochs = int(self.max_iter or DEFAULT_MAX_ITER[self.trainer])
        patience = int(self.patience or DEFAULT_PATIENCE[self.trainer])
        monitor = trainers._Monitor(self.trainer, data, max_epochs, patience, callback, params0)
        if self.trainer == "lm":
            result = trainers.train_lm(
                params0, data, monitor, max_epochs=max_epochs, mu0=self.mu0, mu_dec=self.mu_dec,
                mu_inc=self.mu_inc, mu_max=self.mu_max, min_grad=self.min_grad,
                weight_decay=self.weight_decay, space=self.lm_space, solver=self.lm_solver,
            )  # fmt: skip
        elif self.trainer == "lbfgs":
            result = trainers.train_lbfgs(
                params0, data, monitor, max_epochs=max_epochs, weight_decay=self.weight_decay,
                history_size=int(self.lbfgs_history), tolerance_grad=self.min_grad,
            )  # fmt: skip
        else:
            result = trainers.train_adam(
                params0, data, monitor, max_epochs=max_epochs, weight_decay=self.weight_decay,
                lr=self.lr, batch_size=int(self.batch_size), generator=gen,
            )  # fmt: skip
        return result

    def _set_fitted(self, params: Params, x_scaler: Scaler, y_mean: float, y_std: float) -> None:
        net = MLP(params).to(torch.float64).eval()
        net.requires_grad_(False)
        self.net_ = net
        self.weights_ = params.numpy()
        self.mean_ = x_scaler.mean
        self.std_ = x_scaler.std
        self.y_mean_ = float(y_mean)
        self.y_std_ = float(y_std)
        self.n_features_in_ = int(params.n_features)
        self._folded = FoldedNet.build([(self.weights_, x_scaler, self.y_mean_, self.y_std_)])

    # -- predict -----------------------------------------------------------------------------
    def predict(self, X: npt.ArrayLike, *, backend: Literal["numpy", "torch"] = "numpy") -> Any:
        """Bolt angle (degrees).

        Args:
            X: (N, p) features, or one scan's (p,) features.
            backend: 'numpy' (scalers folded into the weights; the fast path) or 'torch' (the
                trained ``net_`` on standardised inputs; same values to rounding).

        Returns:
            (N,) float64 degrees, or a float for a (p,) input.
        """
        folded = self._check_fitted()
        Xa, single = _as_features(X, "X", self.n_features_in_)
        if backend == "numpy":
            out = folded.members_predict(Xa)[:, 0]
        elif backend == "torch":
            with torch.no_grad():
                z = torch.from_numpy((Xa - self.mean_) / self.std_)
                out = self.net_(z).numpy() * self.y_std_ + self.y_mean_
        else:
            raise ValueError(f"backend must be 'numpy' or 'torch', got {backend!r}")
        return float(out[0]) if single else out

    # -- fitted state (model files, ensembles) -----------------------------------------------
    def state_dict(self) -> dict[str, torch.Tensor]:
        """The fitted state as float64 tensors (copies): ``STATE_KEYS``.

        ``W1`` (n_hidden, p), ``b1`` (n_hidden,), ``W2`` (n_hidden,), ``b2`` () of the net on
        standardised data; ``x_mean`` / ``x_std`` (p,) and ``y_mean`` / ``y_std`` () its scalers
        (features in their units, mm; the target in degrees).

        Raises:
            NotFittedError: Before ``fit`` / ``load`` / ``load_state_dict``.
        """
        self._check_fitted()
        w = self.weights_
        return {
            "W1": torch.from_numpy(w["W1"].copy()),
            "b1": torch.from_numpy(w["b1"].copy()),
            "W2": torch.from_numpy(w["W2"].copy()),
            "b2": torch.tensor(float(w["b2"]), dtype=torch.float64),
            "x_mean": torch.from_numpy(self.mean_.copy()),
            "x_std": torch.from_numpy(self.std_.copy()),
            "y_mean": torch.tensor(self.y_mean_, dtype=torch.float64),
            "y_std": torch.tensor(self.y_std_, dtype=torch.float64),
        }

    def load_state_dict(
        self, state: Mapping[str, torch.Tensor], *, n_features: int | None = None, where: str = ""
    ) -> AngleRegressor:
        """Make this estimator fitted with ``state`` (as ``state_dict`` returns it); returns self.

        Earlier fitted attributes are cleared first; the hyperparameters stay, and ``n_hidden``
        must match the tensors.

        Args:
            state: Tensors named ``STATE_KEYS``; extra keys are refused.
            n_features: The expected number of inputs p (None: taken from ``W1``).
            where: Prefix of the tensor names in messages (e.g. ``"members.2."``).

        Raises:
            ValueError: A tensor missing, extra, of the wrong shape, not finite, or a scale <= 0.
        """
        unknown = sorted(set(state) - set(STATE_KEYS))
        if unknown:
            raise ValueError(f"unexpected tensor(s) {', '.join(where + k for k in unknown)}")
        if "W1" not in state:
            raise ValueError(f"missing tensor {where}W1")
        n_hidden = int(self.n_hidden)
        p = int(state["W1"].shape[-1]) if n_features is None else int(n_features)
        shapes = {
            "W1": (n_hidden, p), "b1": (n_hidden,), "W2": (n_hidden,), "b2": (),
            "x_mean": (p,), "x_std": (p,), "y_mean": (), "y_std": (),
        }  # fmt: skip
        for key, shape in shapes.items():
            if key not in state:
                raise ValueError(f"missing tensor {where}{key}")
            if tuple(state[key].shape) != shape:
                raise ValueError(f"tensor {where}{key} has shape {tuple(state[key].shape)}, expected {shape}")
            if not bool(torch.isfinite(state[key]).all()):
                raise ValueError(f"tensor {where}{key} contains NaN or inf")
        f64 = {k: state[k].to(torch.float64) for k in shapes}
        if not bool((f64["x_std"] > 0).all()) or float(f64["y_std"]) <= 0:
            raise ValueError(f"{where}x_std / y_std must be > 0")
        self._reset()
        params = Params(f64["W1"].clone(), f64["b1"].clone(), f64["W2"].clone(), f64["b2"].clone())
        scaler = Scaler(f64["x_mean"].numpy().copy(), f64["x_std"].numpy().copy())
        self._set_fitted(params, scaler, float(f64["y_mean"]), float(f64["y_std"]))
        return self

    @classmethod
    def load(cls, path: str | Path, expected_config_hash: str | None = None) -> AngleRegressor:
        """Read a model written by ``save``. See ``cpd_viewer.model.load_model``."""
        from cpd_viewer.model.persist import load_model

        return load_model(Path(path), expected_config_hash, expected_kind=cls)  # type: ignore[return-value]


__all__ = ["DEG_PER_STATE", "STATE_KEYS", "AngleRegressor", "angle_to_state", "angle_to_travel_mm"]


def __getattr__(name: str) -> Any:
    """``EnsembleRegressor`` moved to ``cpd_viewer.model.ensemble``; the old import path still works."""
    if name == "EnsembleRegressor":
        from cpd_viewer.model.ensemble import EnsembleRegressor

        return EnsembleRegressor
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
