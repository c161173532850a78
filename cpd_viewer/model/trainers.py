"""The three trainers (Levenberg-Marquardt, L-BFGS, Adam) and their shared early stopping.

Every trainer minimises the same objective on the standardised target,

    L(theta) = sum_i w_i (out_i - y_i)^2 / sum_i w_i  +  weight_decay * |theta|^2,

evaluates the (weighted) validation MSE after every epoch, stops after ``patience`` epochs without
a new best validation loss (MATLAB's ``max_fail``), and returns the best-validation weights. With no
validation part it runs to its own stopping rule and returns the last weights.

One "epoch" is one accepted LM step, one L-BFGS iteration (with its strong-Wolfe line search), or
one pass of Adam over shuffled mini-batches.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from cpd_viewer.errors import CpdError
from cpd_viewer.model import lm
from cpd_viewer.model.net import MLP, Params, forward


class TrainingCancelled(CpdError):
    """Training was stopped by its callback (returned False, or raised this)."""


@dataclass(frozen=True)
class TrainInfo:
    """What a training callback receives after every epoch (the app's live loss curve and progress)."""

    trainer: str
    """'lm', 'lbfgs' or 'adam'."""
    epoch: int
    """Epochs completed, 1-based."""
    max_epochs: int
    """Upper bound on epochs (early stopping usually ends sooner)."""
    train_loss: float
    """Weighted MSE of the standardised target on the fit part (no penalty term)."""
    val_loss: float | None
    """Same on the validation part; None without one."""
    train_rmse_deg: float
    """``sqrt(train_loss)`` in degrees."""
    val_rmse_deg: float | None
    """``sqrt(val_loss)`` in degrees; None without a validation part."""
    best_epoch: int
    """Epoch of the best validation loss so far (the weights fit will return)."""
    val_fails: int
    """Consecutive epochs without a new best validation loss."""
    elapsed_s: float
    """Wall time since the trainer started (s)."""
    mu: float | None = None
    """LM damping after this epoch; None for other trainers."""
    lr: float | None = None
    """Adam learning rate during this epoch; None for other trainers."""
    member: int = 0
    """Ensemble member being trained (0-based)."""
    n_members: int = 1
    """Ensemble size (1 for a single regressor)."""

    @property
    def progress(self) -> float:
        """Fraction of the worst-case work done, in [0, 1], across ensemble members."""
        return min(1.0, (self.member + self.epoch / max(1, self.max_epochs)) / max(1, self.n_members))


Callback = Callable[[TrainInfo], bool | None]
"""Called after every epoch; returning ``False`` (not None) cancels training."""


@dataclass
class FitData:
    """Standardised training tensors (float64). Weights are None for unweighted fits."""

    Xt: torch.Tensor
    """(Nt, p) fit part."""
    yt: torch.Tensor
    """(Nt,) fit part target."""
    wt: torch.Tensor | None
    """(Nt,) fit part sample weights, or None."""
    Xv: torch.Tensor | None
    """(Nv, p) validation part, or None."""
    yv: torch.Tensor | None
    """(Nv,) validation target, or None."""
    wv: torch.Tensor | None
    """(Nv,) validation weights, or None."""
    y_std: float
    """Target std in degrees (converts losses to RMSE in degrees)."""


@dataclass
class TrainResult:
    params: Params
    """Best-validation (or final) weights."""
    n_iter: int
    """Epochs run."""
    best_iter: int
    """Epoch whose weights were returned (0: the initial weights)."""
    stop_reason: str
    """Why training ended: 'max_iter', 'early_stopping', 'min_grad', 'mu_max', 'converged'."""
    history: list[dict[str, float | None]] = field(default_factory=list)
    """Per epoch: epoch, train_loss, val_loss, mu, lr; LM: trials (damping values tried) and
    cholesky (how many of them needed an N x N / P x P Cholesky)."""
    train_loss: float = math.nan
    """Train MSE (standardised) of the returned weights."""
    val_loss: float | None = None
    """Validation MSE (standardised) of the returned weights."""


def weighted_mse(out: torch.Tensor, y: torch.Tensor, w: torch.Tensor | None) -> torch.Tensor:
    r2 = (out - y) ** 2
    return r2.mean() if w is None else (w * r2).sum() / w.sum()


class _Monitor:
    """History, validation, early stopping, best weights and the callback, shared by the trainers."""

    def __init__(
        self, trainer: str, data: FitData, max_epochs: int, patience: int, callback: Callback | None, params0: Params
    ) -> None:
        self.trainer = trainer
        self.data = data
        self.max_epochs = max_epochs
        self.patience = patience
        self.callback = callback
        self.t0 = time.perf_counter()
        self.history: list[dict[str, float | None]] = []
        self.best_epoch = 0
        self.fails = 0
        self.has_val = data.Xv is not None
        self.best_val = self.val_loss(params0) if self.has_val else math.inf
        self.best_train = self.train_loss(params0)
        self.best_params = params0.clone()

    @torch.no_grad()
    def train_loss(self, params: Params) -> float:
        return float(weighted_mse(forward(params, self.data.Xt), self.data.yt, self.data.wt))

    @torch.no_grad()
    def val_loss(self, params: Params) -> float:
        Xv, yv = self.data.Xv, self.data.yv
        if Xv is None or yv is None:
            raise RuntimeError("no validation part")
        return float(weighted_mse(forward(params, Xv), yv, self.data.wv))

    def end_epoch(
        self,
        epoch: int,
        params: Params,
        train_loss: float | None = None,
        *,
        mu: float | None = None,
        lr: float | None = None,
        trials: int | None = None,
        cholesky: int | None = None,
    ) -> bool:
        """Record an epoch; True when early stopping says stop. Raises ``TrainingCancelled``."""
        tl = self.train_loss(params) if train_loss is None else train_loss
        vl = self.val_loss(params) if self.has_val else None
        if vl is not None:
            if vl < self.best_val:
                self.best_val, self.best_train, self.best_epoch, self.fails = vl, tl, epoch, 0
                self.best_params = params.clone()
            else:
                self.fails += 1
        else:  # no validation part: the latest weights are the result
            self.best_train, self.best_epoch = tl, epoch
            self.best_params = params.clone()
        self.history.append(
            {
                "epoch": epoch,
                "train_loss": tl,
                "val_loss": vl,
                "mu": mu,
                "lr": lr,
                "trials": trials,
                "cholesky": cholesky,
            }
        )
        if self.callback is not None:
            ys = self.data.y_std
            info = TrainInfo(
                trainer=self.trainer,
                epoch=epoch,
                max_epochs=self.max_epochs,
                train_loss=tl,
                val_loss=vl,
                train_rmse_deg=math.sqrt(max(tl, 0.0)) * ys,
                val_rmse_deg=None if vl is None else math.sqrt(max(vl, 0.0)) * ys,
                best_epoch=self.best_epoch,
                val_fails=self.fails,
                elapsed_s=time.perf_counter() - self.t0,
                mu=mu,
                lr=lr,
            )
            if self.callback(info) is False:
                raise TrainingCancelled(f"{self.trainer} training cancelled by the callback after epoch {epoch}")
        return self.has_val and self.fails >= self.patience

    def result(self, n_iter: int, stop_reason: str) -> TrainResult:
        return TrainResult(
            params=self.best_params,
            n_iter=n_iter,
            best_iter=self.best_epoch,
            stop_reason=stop_reason,
            history=self.history,
            train_loss=self.best_train,
            val_loss=self.best_val if self.has_val else None,
        )


_MU_MIN = 1e-12  # floor of the LM damping: below it J J^T + mu I is singular to rounding anyway
_LANCZOS_BACKOFF = 5  # epochs on Cholesky after a Lanczos solve did not converge


def train_lm(
    params0: Params,
    data: FitData,
    monitor: _Monitor,
    *,
    max_epochs: int,
    mu0: float,
    mu_dec: float,
    mu_inc: float,
    mu_max: float,
    min_grad: float,
    weight_decay: float,
    space: str = "auto",
    solver: str = "lanczos",
) -> TrainResult:
    """Levenberg-Marquardt (MATLAB ``trainlm`` rules) with the step solved in sample or weight space.

    Each epoch tries ``mu``, ``mu * mu_inc``, ... until a step lowers the objective (then
    ``mu *= mu_dec``); it stops when ``mu`` exceeds ``mu_max``. ``space='auto'`` solves the N x N
    sample-space system when N <= P and the P x P weight-space one otherwise (same step);
    ``solver`` picks how the sample-space system is solved (``lm.SampleSpaceSystem``).
    """
    X, y, w = data.Xt, data.yt, data.wt
    N = len(X)
    n, p = params0.n_hidden, params0.n_features
    P = params0.n_params
    s = None if w is None else torch.sqrt(w)
    total_w = float(N if w is None else w.sum())
    lam = weight_decay * total_w  # objective * total_w = |r_s|^2 + lam |theta|^2
    use_sample = space == "sample" or (space == "auto" and N <= P)
    K1 = lm.input_gram(X) if use_sample else None

    def evaluate(params: Params) -> tuple[lm.LinearisedNet, torch.Tensor, float]:
        lin = lm.linearise(params, X, s)
        r = lin.out - y if s is None else s * (lin.out - y)
        obj = float(r @ r)
        if lam:
            theta = params.flat()
            obj += lam * float(theta @ theta)
        return lin, r, obj

    params = params0
    lin, r, obj = evaluate(params)
    mu = mu0
    epoch = 0
    stop = "max_iter"
    buffer = torch.empty(N, N, dtype=X.dtype) if use_sample else None  # J J^T, reused every epoch
    skip_lanczos = 0  # epochs left on Cholesky after Lanczos failed to converge
    while epoch < max_epochs:
        theta = params.flat()
        if use_sample:
            method = "cholesky" if skip_lanczos else solver
            system = lm.SampleSpaceSystem(lin, X, K1, r, params, lam, method=method, buffer=buffer)  # type: ignore[arg-type]
            grad_norm = system.grad_norm()
        else:
            J = lm.explicit_jacobian(lin, X)
            grad_norm = float((J.T @ r + lam * theta).norm())
        if 2.0 * grad_norm / total_w < min_grad:  # gradient of the mean objective
            stop = "min_grad"
            break
        accepted = False
        trials = 0
        while mu <= mu_max:
            trials += 1
            delta = system.step(mu) if use_sample else lm.lm_step_weight_space(J, r, theta, mu, lam)
            if delta is not None:
                new_params = Params.from_flat(theta + delta, n, p)
                new_lin, new_r, new_obj = evaluate(new_params)
                if math.isfinite(new_obj) and new_obj < obj:
                    params, lin, r, obj = new_params, new_lin, new_r, new_obj
                    mu = max(mu * mu_dec, _MU_MIN)
                    accepted = True
                    break
            mu *= mu_inc
        if not accepted:
            stop = "mu_max"
            break
        epoch += 1
        train_mse = float((r @ r) / total_w)
        n_chol = system.n_cholesky if use_sample else trials
        if use_sample and solver == "lanczos":
            # a fallback means this spectrum does not suit Lanczos: stay on Cholesky a while
            skip_lanczos = _LANCZOS_BACKOFF if (method == "lanczos" and n_chol) else max(0, skip_lanczos - 1)
        if monitor.end_epoch(epoch, params, train_mse, mu=mu, trials=trials, cholesky=n_chol):
            stop = "early_stopping"
            break
    return monitor.result(epoch, stop)


def _objective(net: MLP, X: torch.Tensor, y: torch.Tensor, w: torch.Tensor | None, weight_decay: float) -> torch.Tensor:
    loss = weighted_mse(net(X), y, w)
    if weight_decay:
        loss = loss + weight_decay * sum((q**2).sum() for q in net.parameters())
    return loss


def train_lbfgs(
    params0: Params,
    data: FitData,
    monitor: _Monitor,
    *,
    max_epochs: int,
    weight_decay: float,
    history_size: int,
    tolerance_grad: float,
) -> TrainResult:
    """Full-batch ``torch.optim.LBFGS`` with a strong-Wolfe line search, one iteration per epoch."""
    net = MLP(params0)
    opt = torch.optim.LBFGS(
        net.parameters(),
        lr=1.0,
        max_iter=1,
        max_eval=30,
        history_size=history_size,
        tolerance_grad=tolerance_grad,
        tolerance_change=1e-15,
        line_search_fn="strong_wolfe",
    )

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = _objective(net, data.Xt, data.yt, data.wt, weight_decay)
        loss.backward()
        return loss

    state = opt.state[next(iter(net.parameters()))]
    stop = "max_iter"
    epoch = 0
    while epoch < max_epochs:
        before = state.get("n_iter", 0)
        opt.step(closure)
        if state.get("n_iter", 0) == before:  # gradient below tolerance: LBFGS made no step
            stop = "converged"
            break
        epoch += 1
        if monitor.end_epoch(epoch, net.params()):
            stop = "early_stopping"
            break
        if not math.isfinite(monitor.history[-1]["train_loss"] or 0.0):
            stop = "diverged"
            break
    return monitor.result(epoch, stop)


def train_adam(
    params0: Params,
    data: FitData,
    monitor: _Monitor,
    *,
    max_epochs: int,
    weight_decay: float,
    lr: float,
    batch_size: int,
    generator: torch.Generator,
) -> TrainResult:
    """Adam on shuffled mini-batches, learning rate cosine-annealed from ``lr`` to ``lr / 100``."""
    net = MLP(params0)
    opt = torch.optim.Adam(net.parameters(), lr=lr, fused=True)  # one kernel per step: fewer thread hand-offs
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max_epochs, eta_min=lr / 100)
    X, y, w = data.Xt, data.yt, data.wt
    stop = "max_iter"
    epoch = 0
    while epoch < max_epochs:
        current_lr = float(opt.param_groups[0]["lr"])
        perm = torch.randperm(len(X), generator=generator)
        for idx in perm.split(batch_size):
            opt.zero_grad()
            loss = _objective(net, X[idx], y[idx], None if w is None else w[idx], weight_decay)
            loss.backward()
            opt.step()
        sched.step()
        epoch += 1
        if monitor.end_epoch(epoch, net.params(), lr=current_lr):
            stop = "early_stopping"
            break
        if not math.isfinite(monitor.history[-1]["train_loss"] or 0.0):
            stop = "diverged"
            break
    return monitor.result(epoch, stop)
