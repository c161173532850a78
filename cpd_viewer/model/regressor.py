"""``AngleRegressor`` (the paper's net) and ``EnsembleRegressor`` (its uncertainty), sklearn-style.

Units: features as the pipeline gives them (sorted projection distances, mm); targets and
predictions are bolt angles in degrees (0 = fully loose ... 270 = state 7). ``predict_state`` maps
them to the paper's continuous states ``1 + angle / 45`` and ``predict_travel_mm`` to bolt travel
``pitch_mm * angle / 360``.
"""

from __future__ import annotations

import hashlib
import inspect
import math
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import torch

from cpd_viewer.errors import NotFittedError
from cpd_viewer.model import trainers
from cpd_viewer.model.net import MLP, FloatArray, FoldedNet, Params, Scaler, init_params
from cpd_viewer.model.trainers import Callback, FitData, TrainInfo

DEG_PER_STATE = 45.0
"""Bolt rotation between two consecutive tightness states (degrees)."""

TRAINERS = ("lm", "lbfgs", "adam")
DEFAULT_MAX_ITER = {"lm": 100, "lbfgs": 1000, "adam": 300}
"""Epoch limit per trainer when ``max_iter`` is None. An LM epoch on 3,150 x 4000 costs ~0.25 s
(one or two N x N Cholesky factorisations), so 100 epochs keep a fit within ~30 s; MATLAB's
default is 1000, reached only when validation keeps improving."""
DEFAULT_PATIENCE = {"lm": 6, "lbfgs": 20, "adam": 20}
"""Early-stopping patience per trainer when ``patience`` is None (LM: MATLAB's ``max_fail = 6``)."""
def angle_to_state(angle_deg: npt.ArrayLike) -> FloatArray:
    """Continuous tightness state ``1 + angle / 45`` (0 deg -> 1, 270 deg -> 7); not clipped."""
    return 1.0 + np.asarray(angle_deg, dtype=np.float64) / DEG_PER_STATE


def angle_to_travel_mm(angle_deg: npt.ArrayLike, pitch_mm: float) -> FloatArray:
    """Bolt travel ``pitch_mm * angle / 360`` (mm) for a thread pitch in mm."""
    try:
        pitch = float(pitch_mm)
    except (TypeError, ValueError):
        pitch = math.nan
    if not (math.isfinite(pitch) and pitch > 0):
        raise ValueError(f"pitch_mm must be a finite number > 0 mm, got {pitch_mm!r}")
    return pitch * np.asarray(angle_deg, dtype=np.float64) / 360.0


def _as_features(X: npt.ArrayLike, name: str = "X", n_features: int | None = None) -> tuple[FloatArray, bool]:
    """(N, p) float64 finite array and whether the input was one (p,) sample."""
    arr = np.asarray(X, dtype=np.float64)
    single = arr.ndim == 1
    if single:
        arr = arr[None, :]
    if arr.ndim != 2:
        raise ValueError(f"{name} must have shape (N, p) or (p,), got {arr.shape}")
    if n_features is not None and arr.shape[1] != n_features:
        raise ValueError(f"{name} has {arr.shape[1]} features but the model was trained on {n_features}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf")
    return arr, single


def _split(
    n: int, groups: FloatArray | None, fraction: float, rng: np.random.Generator
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Train / validation indices. By whole groups when given, so validation groups are unseen."""
    all_idx = np.arange(n)
    if fraction <= 0:
        return all_idx, all_idx[:0]
    target = max(1, int(round(fraction * n)))
    if groups is not None:
        uniq, inverse = np.unique(groups, return_inverse=True)
        if len(uniq) >= 2:
            counts = np.bincount(inverse)
            chosen: list[int] = []
            total = 0
            for g in rng.permutation(len(uniq)):
                if total >= target or len(chosen) == len(uniq) - 1:
                    break
                chosen.append(int(g))
                total += int(counts[g])
            val_mask = np.isin(inverse, chosen)
            return all_idx[~val_mask], all_idx[val_mask]
        warnings.warn(
            "groups has a single value: the validation part is split by sample, so it is not unseen",
            UserWarning,
            stacklevel=4,
        )
    if n < 2:
        return all_idx, all_idx[:0]
    target = min(target, n - 1)
    perm = rng.permutation(n)
    return np.sort(perm[target:]), np.sort(perm[:target])


@contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    """Run with ``n`` torch intra-op threads (None: unchanged), restoring the previous count."""
    if n is None:
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _training_set_id(X: FloatArray, y: FloatArray, groups: Any, w: FloatArray | None) -> str:
    h = hashlib.sha256()
    h.update(repr(X.shape).encode())
    h.update(np.ascontiguousarray(X).tobytes())
    h.update(np.ascontiguousarray(y).tobytes())
    if groups is not None:
        h.update(repr(np.asarray(groups).tolist()).encode())
    if w is not None:
        h.update(np.ascontiguousarray(w).tobytes())
    return h.hexdigest()[:16]


class _Estimator:
    """``get_params`` / ``set_params`` from the ``__init__`` signature, and the derived outputs."""

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """Hyperparameters as passed to ``__init__``."""
        names = [p for p in inspect.signature(type(self).__init__).parameters if p != "self"]
        out = {name: getattr(self, name) for name in names}
        if deep:
            for name, value in list(out.items()):
                if isinstance(value, _Estimator):
                    out.update({f"{name}__{k}": v for k, v in value.get_params().items()})
        return out

    def set_params(self, **params: Any) -> _Estimator:
        """Set hyperparameters (``estimator__x`` reaches a nested estimator); returns self."""
        valid = self.get_params(deep=False)
        for key, value in params.items():
            head, _, rest = key.partition("__")
            if head not in valid:
                raise ValueError(f"invalid parameter {head!r} for {type(self).__name__}; valid: {', '.join(valid)}")
            if rest:
                getattr(self, head).set_params(**{rest: value})
            else:
                setattr(self, head, value)
        return self

    def __repr__(self) -> str:
        sig = inspect.signature(type(self).__init__).parameters
        args = [
            f"{k}={v!r}" for k, v in self.get_params(deep=False).items() if sig[k].default is inspect.Parameter.empty or v != sig[k].default
        ]
        return f"{type(self).__name__}({', '.join(args)})"

    def _reset(self) -> None:
        for key in [k for k in vars(self) if k.endswith("_") and not k.startswith("__")]:
            delattr(self, key)
        self._folded: FoldedNet | None = None

    def _check_fitted(self) -> FoldedNet:
        folded = getattr(self, "_folded", None)
        if folded is None:
            raise NotFittedError(f"this {type(self).__name__} is not fitted: call fit() or load() first")
        return folded

    def predict(self, X: npt.ArrayLike) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    def predict_state(self, X: npt.ArrayLike) -> Any:
        """Continuous tightness state ``1 + angle / 45`` (not clipped to 1..7); shape as ``predict``."""
        out = angle_to_state(self.predict(X))
        return float(out) if out.ndim == 0 else out

    def predict_travel_mm(self, X: npt.ArrayLike, pitch_mm: float) -> Any:
        """Bolt travel ``pitch_mm * angle / 360`` (mm); shape as ``predict``."""
        out = angle_to_travel_mm(self.predict(X), pitch_mm)
        return float(out) if out.ndim == 0 else out

    def save(self, path: str | Path, *, config: Any = None, metadata: dict[str, Any] | None = None) -> Path:
        """Write ``path`` (weights, ``.pt``) and ``path.with_suffix('.json')`` (metadata), atomically.

        Args:
            path: weights file, must end in ``.pt``; the JSON sidecar goes beside it.
            config: the ``PipelineConfig`` (or its dict) the features came from; its hash is stored
                and checked by ``load(..., expected_config_hash=...)``.
            metadata: extra JSON-able fields; ``training_set_id`` and ``metrics`` keys override or
                extend the fitted ones, the rest is stored under ``"metadata"``.

        Returns:
            The weights path.
        """
        from cpd_viewer.model.persist import save_model

        return save_model(self, Path(path), config=config, metadata=metadata)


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
        if self.num_threads is not None and not (isinstance(self.num_threads, (int, np.integer)) and self.num_threads >= 1):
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
                training. Without it the split is by sample.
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

    # -- persistence -------------------------------------------------------------------------
    def _state_tensors(self) -> dict[str, torch.Tensor]:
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

    def _load_state(self, t: dict[str, torch.Tensor], n_hidden: int, n_features: int, where: str) -> None:
        """Set fitted state from ``_state_tensors`` output; ``ValueError`` on inconsistent shapes."""
        shapes = {
            "W1": (n_hidden, n_features), "b1": (n_hidden,), "W2": (n_hidden,), "b2": (),
            "x_mean": (n_features,), "x_std": (n_features,), "y_mean": (), "y_std": (),
        }  # fmt: skip
        for key, shape in shapes.items():
            if key not in t:
                raise ValueError(f"missing tensor {where}{key}")
            if tuple(t[key].shape) != shape:
                raise ValueError(f"tensor {where}{key} has shape {tuple(t[key].shape)}, expected {shape}")
            if not bool(torch.isfinite(t[key]).all()):
                raise ValueError(f"tensor {where}{key} contains NaN or inf")
        f64 = {k: t[k].to(torch.float64) for k in shapes}
        if not bool((f64["x_std"] > 0).all()) or float(f64["y_std"]) <= 0:
            raise ValueError(f"{where}x_std / y_std must be > 0")
        params = Params(f64["W1"], f64["b1"], f64["W2"], f64["b2"])
        scaler = Scaler(f64["x_mean"].numpy().copy(), f64["x_std"].numpy().copy())
        self._set_fitted(params, scaler, float(f64["y_mean"]), float(f64["y_std"]))

    @classmethod
    def load(cls, path: str | Path, expected_config_hash: str | None = None) -> AngleRegressor:
        """Read a model written by ``save``. See ``cpd_viewer.model.load_model``."""
        from cpd_viewer.model.persist import load_model

        return load_model(Path(path), expected_config_hash, expected_kind=cls)  # type: ignore[return-value]


class EnsembleRegressor(_Estimator):
    """``n_members`` ``AngleRegressor``s with different seeds; their spread is the uncertainty.

    Member ``i`` is a clone of ``estimator`` with its own seed (so its own weight init and its own
    validation fasteners). With ``bootstrap=True`` each member also trains on a bootstrap resample
    (of whole groups when ``fit`` gets ``groups``), passed as integer sample weights so duplicates
    never straddle the train / validation split. Seeds alone are the default: deep-ensemble results
    (Lakshminarayanan et al. 2017) found bagging no better for uncertainty and worse for accuracy.

    Args:
        estimator: the member template (hyperparameters only); None = ``AngleRegressor()``.
        n_members: ensemble size (>= 2 for a non-zero std).
        bootstrap: resample the training set per member.
        seed: seeds the member seeds and the bootstrap draws.
    """

    def __init__(
        self, estimator: AngleRegressor | None = None, n_members: int = 5, *, bootstrap: bool = False, seed: int = 0
    ) -> None:
        self.estimator = estimator
        self.n_members = n_members
        self.bootstrap = bootstrap
        self.seed = seed

    def _member_seeds(self) -> list[int]:
        return [int(np.random.SeedSequence([int(self.seed), i]).generate_state(1)[0] >> 1) for i in range(self.n_members)]

    def fit(
        self,
        X: npt.ArrayLike,
        y: npt.ArrayLike,
        *,
        groups: npt.ArrayLike | None = None,
        sample_weight: npt.ArrayLike | None = None,
        callback: Callback | None = None,
    ) -> EnsembleRegressor:
        """Train every member from scratch (arguments as ``AngleRegressor.fit``).

        The callback's ``TrainInfo`` carries ``member`` / ``n_members``; ``progress`` spans all members.

        Returns:
            self, with ``members_`` (list of fitted ``AngleRegressor``), ``n_features_in_``,
            ``metrics_`` (per-member metrics and their mean) and ``training_set_id_``.
        """
        self._reset()
        if not (isinstance(self.n_members, (int, np.integer)) and self.n_members >= 1):
            raise ValueError(f"n_members must be an int >= 1, got {self.n_members!r}")
        base = self.estimator if self.estimator is not None else AngleRegressor()
        if not isinstance(base, AngleRegressor):
            raise ValueError(f"estimator must be an AngleRegressor, got {type(base).__name__}")
        Xa, _ = _as_features(X, "X")
        ya = np.asarray(y, dtype=np.float64)
        if ya.shape != (len(Xa),):
            raise ValueError(f"y must have shape ({len(Xa)},), got {ya.shape}")
        ga = None if groups is None else np.asarray(groups)
        if ga is not None and ga.shape != (len(Xa),):
            raise ValueError(f"groups must have shape ({len(Xa)},), got {ga.shape}")
        w0 = np.ones(len(Xa)) if sample_weight is None else np.asarray(sample_weight, dtype=np.float64)
        if w0.shape != (len(Xa),):
            raise ValueError(f"sample_weight must have shape ({len(Xa)},), got {w0.shape}")
        boot_rng = np.random.default_rng(np.random.SeedSequence([int(self.seed), 10**6]))
        members: list[AngleRegressor] = []
        for i, member_seed in enumerate(self._member_seeds()):
            params = base.get_params(deep=False)
            params["seed"] = member_seed
            member = AngleRegressor(**params)
            Xi, yi, gi = Xa, ya, ga
            wi = None if sample_weight is None else w0
            if self.bootstrap:
                if ga is not None:
                    uniq, inverse = np.unique(ga, return_inverse=True)
                    counts = np.bincount(boot_rng.integers(0, len(uniq), len(uniq)), minlength=len(uniq))[inverse]
                else:
                    counts = np.bincount(boot_rng.integers(0, len(Xa), len(Xa)), minlength=len(Xa))
                keep = np.flatnonzero(counts * w0 > 0)
                Xi, yi = Xa[keep], ya[keep]
                gi = None if ga is None else ga[keep]
                wi = (counts * w0)[keep].astype(np.float64)

            member_cb = None
            if callback is not None:

                def member_cb(info: TrainInfo, _i: int = i) -> bool | None:
                    return callback(replace(info, member=_i, n_members=int(self.n_members)))  # type: ignore[misc]

            member.fit(Xi, yi, groups=gi, sample_weight=wi, callback=member_cb)
            members.append(member)
        self._set_members(members)
        self.training_set_id_ = _training_set_id(Xa, ya, ga, None if sample_weight is None else w0)
        per = [m.metrics_ for m in members]
        self.metrics_ = {
            "members": per,
            "train_rmse_deg": float(np.mean([m["train_rmse_deg"] for m in per])),
            "val_rmse_deg": None
            if any(m["val_rmse_deg"] is None for m in per)
            else float(np.mean([m["val_rmse_deg"] for m in per])),
            "fit_time_s": float(sum(m["fit_time_s"] for m in per)),
        }
        return self

    def _set_members(self, members: list[AngleRegressor]) -> None:
        self.members_ = members
        self.n_features_in_ = members[0].n_features_in_
        self._folded = FoldedNet.build(
            [(m.weights_, Scaler(m.mean_, m.std_), m.y_mean_, m.y_std_) for m in members]
        )

    def predict_members(self, X: npt.ArrayLike) -> FloatArray:
        """(N, n_members) angles (degrees), one column per member; a (p,) input gives (n_members,)."""
        folded = self._check_fitted()
        Xa, single = _as_features(X, "X", self.n_features_in_)
        out = folded.members_predict(Xa)
        return out[0] if single else out

    def predict(self, X: npt.ArrayLike) -> Any:
        """Ensemble mean angle (degrees): (N,), or a float for a (p,) input."""
        out = np.asarray(self.predict_members(X)).mean(axis=-1)
        return float(out) if out.ndim == 0 else out

    def predict_with_uncertainty(
        self, X: npt.ArrayLike, *, unit: Literal["deg", "state", "mm"] = "deg", pitch_mm: float | None = None
    ) -> tuple[Any, Any]:
        """Ensemble mean and spread (std over members, ddof=1) in degrees, states or bolt travel mm.

        Args:
            X: (N, p) features or one (p,) scan.
            unit: 'deg', 'state' (``1 + angle / 45``; std / 45) or 'mm' (needs ``pitch_mm``).
            pitch_mm: thread pitch (mm) for ``unit='mm'``.

        Returns:
            ``(mean, std)``, each (N,) (floats for a (p,) input). The app labels next the scans
            with the largest std.
        """
        members = np.asarray(self.predict_members(X))
        mean = members.mean(axis=-1)
        std = members.std(axis=-1, ddof=1 if members.shape[-1] > 1 else 0)
        if unit == "state":
            mean, std = angle_to_state(mean), std / DEG_PER_STATE
        elif unit == "mm":
            if pitch_mm is None:
                raise ValueError("unit='mm' needs pitch_mm")
            mean, std = angle_to_travel_mm(mean, pitch_mm), angle_to_travel_mm(std, pitch_mm)
        elif unit != "deg":
            raise ValueError(f"unit must be 'deg', 'state' or 'mm', got {unit!r}")
        if mean.ndim == 0:
            return float(mean), float(std)
        return mean, std

    def _state_tensors(self) -> dict[str, torch.Tensor]:
        self._check_fitted()
        out: dict[str, torch.Tensor] = {}
        for i, m in enumerate(self.members_):
            out.update({f"members.{i}.{k}": v for k, v in m._state_tensors().items()})
        return out

    @classmethod
    def load(cls, path: str | Path, expected_config_hash: str | None = None) -> EnsembleRegressor:
        """Read an ensemble written by ``save``. See ``cpd_viewer.model.load_model``."""
        from cpd_viewer.model.persist import load_model

        return load_model(Path(path), expected_config_hash, expected_kind=cls)  # type: ignore[return-value]

