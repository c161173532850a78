"""AngleRegressor: known-function fits per trainer, early stopping on unseen groups, determinism,
refit-from-scratch, the estimator API and the numpy inference path."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import Problem, make_problem, rmse

from cpd_viewer.errors import ModelError, NotFittedError
from cpd_viewer.model import AngleRegressor, TrainInfo, TrainingCancelled, angle_to_state, angle_to_travel_mm

# Stated accuracy on y = 135 + 60 tanh(x0 + 0.5 x1) + 20 x2 + N(0, 2 deg), 400 samples, p = 8, on 500
# noise-free held-out points. The constant predictor scores ~44 deg.
TRAINER_KW = {
    "lm": ({}, 3.0),  # measured 1.4-1.7 deg over seeds 0-2
    "lbfgs": ({}, 3.0),  # measured 1.1-1.4 deg
    "adam": ({"lr": 1e-2}, 4.0),  # measured 2.2 deg
}


@pytest.mark.parametrize("trainer", sorted(TRAINER_KW))
def test_each_trainer_fits_a_known_function(problem: Problem, trainer: str) -> None:
    kw, max_rmse = TRAINER_KW[trainer]
    model = AngleRegressor(trainer=trainer, **kw).fit(problem.X, problem.y, groups=problem.groups)
    err = rmse(model.predict(problem.X_test), problem.y_test)
    const = rmse(np.full_like(problem.y_test, problem.y.mean()), problem.y_test)
    assert const > 40.0
    assert err < max_rmse, f"{trainer}: held-out RMSE {err:.2f} deg"
    assert err < const / 10  # beats the constant predictor by a wide margin
    assert model.n_iter_ >= 1 and 0 <= model.best_iter_ <= model.n_iter_


def test_lm_sample_space_and_weight_space_train_alike(problem: Problem) -> None:
    """N > P here, so 'auto' solves in weight space; the sample-space solve is the same step."""
    kw = {"max_iter": 5, "validation_fraction": 0.0}
    a = AngleRegressor(lm_space="weight", **kw).fit(problem.X, problem.y)
    b = AngleRegressor(lm_space="sample", **kw).fit(problem.X, problem.y)
    np.testing.assert_allclose(a.predict(problem.X_test), b.predict(problem.X_test), rtol=1e-6, atol=1e-5)


def test_lm_sample_space_when_p_exceeds_n() -> None:
    """The issue's regime (P >> N, solved in sample space) on a small scale: 60 samples, p = 200."""
    rng = np.random.default_rng(4)
    latent = rng.normal(size=(90, 2))
    mix = rng.normal(size=(2, 200))
    X = latent @ mix + 0.05 * rng.normal(size=(90, 200))
    y = 135.0 + 50.0 * np.tanh(latent[:, 0]) + 20.0 * latent[:, 1]
    model = AngleRegressor(n_hidden=5, seed=1).fit(X[:60], y[:60])
    assert 5 * 200 + 11 > 60  # P > N: the N x N system
    err = rmse(model.predict(X[60:]), y[60:])
    assert err < 10.0, err  # constant predictor: ~55 deg


def test_early_stopping_validates_on_unseen_groups(problem: Problem) -> None:
    model = AngleRegressor(seed=3).fit(problem.X, problem.y, groups=problem.groups)
    train_groups = set(problem.groups[model.train_index_])
    val_groups = set(problem.groups[model.val_index_])
    assert val_groups and not (train_groups & val_groups)
    assert len(model.train_index_) + len(model.val_index_) == len(problem.X)
    assert 0.15 <= len(model.val_index_) / len(problem.X) < 0.25  # whole groups of 20: 3 of 20 groups
    assert model.metrics_["n_val_groups"] == len(val_groups)
    # the returned weights are the best-validation ones
    pred = model.predict(problem.X[model.val_index_])
    val_mse = np.mean(((pred - problem.y[model.val_index_]) / model.y_std_) ** 2)
    history_val = [h["val_loss"] for h in model.history_]
    assert val_mse == pytest.approx(min(history_val), rel=1e-9)
    assert model.history_[model.best_iter_ - 1]["val_loss"] == min(history_val)


def test_early_stopping_stops_after_patience() -> None:
    """An easy-to-overfit problem: validation stops improving long before max_iter."""
    rng = np.random.default_rng(7)
    X = rng.normal(size=(200, 30))
    y = 100 + 30 * X[:, 0] + rng.normal(0, 15, 200)  # noisy, 30 features: overfits within a few epochs
    groups = np.repeat(np.arange(10), 20)
    model = AngleRegressor(n_hidden=10, max_iter=500, patience=4).fit(X, y, groups=groups)
    assert model.stop_reason_ == "early_stopping"
    assert model.n_iter_ - model.best_iter_ == 4


def test_split_by_sample_without_groups(problem: Problem) -> None:
    model = AngleRegressor(max_iter=2).fit(problem.X, problem.y)
    assert len(model.val_index_) == round(0.15 * len(problem.X))
    assert model.metrics_["n_val_groups"] is None


def test_single_group_warns_and_splits_by_sample(problem: Problem) -> None:
    with pytest.warns(UserWarning, match="single value"):
        model = AngleRegressor(max_iter=2).fit(problem.X, problem.y, groups=np.zeros(len(problem.X)))
    assert len(model.val_index_) > 0


def test_no_validation_runs_to_max_iter(problem: Problem) -> None:
    model = AngleRegressor(trainer="adam", validation_fraction=0.0, max_iter=7).fit(problem.X, problem.y)
    assert model.n_iter_ == 7 and model.best_iter_ == 7 and model.stop_reason_ == "max_iter"
    assert len(model.val_index_) == 0 and model.metrics_["val_rmse_deg"] is None


@pytest.mark.parametrize("trainer", ["lm", "lbfgs", "adam"])
def test_deterministic_from_seed(problem: Problem, trainer: str) -> None:
    kw = {"trainer": trainer, "max_iter": 15}
    a = AngleRegressor(seed=5, **kw).fit(problem.X, problem.y, groups=problem.groups).predict(problem.X_test)
    b = AngleRegressor(seed=5, **kw).fit(problem.X, problem.y, groups=problem.groups).predict(problem.X_test)
    c = AngleRegressor(seed=6, **kw).fit(problem.X, problem.y, groups=problem.groups).predict(problem.X_test)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3


def test_fit_refits_from_scratch(problem: Problem) -> None:
    other = make_problem(seed=9, n=200, p=8)
    kw = {"max_iter": 10, "seed": 2}
    fresh = AngleRegressor(**kw).fit(problem.X, problem.y)
    reused = AngleRegressor(**kw).fit(other.X, other.y, groups=other.groups)
    reused.fit(problem.X, problem.y)
    np.testing.assert_array_equal(reused.predict(problem.X_test), fresh.predict(problem.X_test))
    assert reused.metrics_["n_val_groups"] is None  # nothing left over from the grouped fit
    # a different p refits too
    reused.fit(problem.X[:, :5], problem.y)
    assert reused.n_features_in_ == 5 and reused.weights_["W1"].shape == (10, 5)


def test_not_fitted_error() -> None:
    model = AngleRegressor()
    x = np.zeros((2, 4))
    for call in (model.predict, model.predict_state, lambda X: model.predict_travel_mm(X, 3.0)):
        with pytest.raises(NotFittedError, match="not fitted"):
            call(x)
    assert issubclass(NotFittedError, ModelError) and issubclass(NotFittedError, ValueError)


def test_cancelled_fit_leaves_the_estimator_unfitted(problem: Problem) -> None:
    model = AngleRegressor(max_iter=3).fit(problem.X, problem.y)
    with pytest.raises(TrainingCancelled, match="after epoch 2"):
        model.fit(problem.X, problem.y, callback=lambda info: info.epoch < 2)
    with pytest.raises(NotFittedError):
        model.predict(problem.X_test)

    def raiser(info: TrainInfo) -> None:
        raise TrainingCancelled("user pressed stop")

    with pytest.raises(TrainingCancelled, match="user pressed stop"):
        AngleRegressor(trainer="adam").fit(problem.X, problem.y, callback=raiser)


@pytest.mark.parametrize("trainer", ["lm", "lbfgs", "adam"])
def test_callback_reports_every_epoch(problem: Problem, trainer: str) -> None:
    infos: list[TrainInfo] = []
    model = AngleRegressor(trainer=trainer, max_iter=12).fit(
        problem.X, problem.y, groups=problem.groups, callback=infos.append
    )
    assert [i.epoch for i in infos] == list(range(1, model.n_iter_ + 1))
    last = infos[-1]
    assert last.trainer == trainer and last.max_epochs == 12 and last.val_loss is not None
    assert last.train_rmse_deg == pytest.approx(np.sqrt(last.train_loss) * model.y_std_)
    assert 0 < last.progress <= 1
    assert (last.mu is not None) == (trainer == "lm") and (last.lr is not None) == (trainer == "adam")
    assert infos[-1].elapsed_s >= infos[0].elapsed_s


def test_numpy_inference_equals_torch_inference(problem: Problem) -> None:
    model = AngleRegressor(max_iter=10).fit(problem.X, problem.y)
    a = model.predict(problem.X_test)
    b = model.predict(problem.X_test, backend="torch")
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)
    far = problem.X_test * 50  # saturated sigmoids: no overflow on the numpy path
    np.testing.assert_allclose(model.predict(far), model.predict(far, backend="torch"), rtol=1e-12, atol=1e-9)
    one = model.predict(problem.X_test[3])
    assert isinstance(one, float) and one == pytest.approx(a[3], abs=1e-9)


def test_state_and_travel_outputs(problem: Problem) -> None:
    model = AngleRegressor(max_iter=5).fit(problem.X, problem.y)
    deg = model.predict(problem.X_test)
    np.testing.assert_allclose(model.predict_state(problem.X_test), 1 + deg / 45)
    np.testing.assert_allclose(model.predict_travel_mm(problem.X_test, pitch_mm=3.0), 3.0 * deg / 360)
    assert angle_to_state(270.0) == 7.0 and angle_to_state(0.0) == 1.0
    assert angle_to_travel_mm(360.0, 2.5) == 2.5
    with pytest.raises(ValueError, match="pitch_mm"):
        model.predict_travel_mm(problem.X_test, pitch_mm=0.0)


def test_constant_feature_and_constant_target_are_guarded(problem: Problem) -> None:
    X = problem.X.copy()
    X[:, 3] = 7.0  # zero spread
    model = AngleRegressor(max_iter=5).fit(X, problem.y)
    assert model.std_[3] == 1.0
    assert np.isfinite(model.predict(problem.X_test)).all()  # the feature moves at test time
    flat = AngleRegressor(max_iter=3).fit(problem.X, np.full(len(problem.X), 90.0))
    np.testing.assert_allclose(flat.predict(problem.X_test), 90.0, atol=0.1)


def test_sample_weight_equals_duplicated_rows(problem: Problem) -> None:
    X, y = problem.X[:120], problem.y[:120]
    counts = np.random.default_rng(0).integers(1, 4, len(X))
    kw = {"validation_fraction": 0.0, "max_iter": 8}
    weighted = AngleRegressor(**kw).fit(X, y, sample_weight=counts)
    duplicated = AngleRegressor(**kw).fit(np.repeat(X, counts, axis=0), np.repeat(y, counts))
    np.testing.assert_allclose(
        weighted.predict(problem.X_test), duplicated.predict(problem.X_test), rtol=1e-6, atol=1e-6
    )


def test_weight_decay_shrinks_weights(problem: Problem) -> None:
    plain = AngleRegressor(max_iter=20, validation_fraction=0.0).fit(problem.X, problem.y)
    decayed = AngleRegressor(max_iter=20, validation_fraction=0.0, weight_decay=1e-2).fit(problem.X, problem.y)
    norm = lambda m: sum(float(np.sum(v**2)) for v in m.weights_.values())  # noqa: E731
    assert norm(decayed) < 0.5 * norm(plain)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"trainer": "sgd"}, "trainer"),
        ({"n_hidden": 0}, "n_hidden"),
        ({"validation_fraction": 1.0}, "validation_fraction"),
        ({"mu0": -1.0}, "mu0"),
        ({"batch_size": 0}, "batch_size"),
        ({"patience": 0}, "patience"),
    ],
)
def test_bad_hyperparameters_raise_at_fit(problem: Problem, kwargs: dict, match: str) -> None:
    model = AngleRegressor(**kwargs)  # __init__ stores only
    with pytest.raises(ValueError, match=match):
        model.fit(problem.X, problem.y)


def test_bad_data_raises(problem: Problem) -> None:
    model = AngleRegressor(max_iter=2)
    with pytest.raises(ValueError, match="400 samples but y has 399"):
        model.fit(problem.X, problem.y[:-1])
    X = problem.X.copy()
    X[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        model.fit(X, problem.y)
    with pytest.raises(ValueError, match="groups"):
        model.fit(problem.X, problem.y, groups=problem.groups[:10])
    with pytest.raises(ValueError, match="sample_weight"):
        model.fit(problem.X, problem.y, sample_weight=-np.ones(len(problem.y)))
    model.fit(problem.X, problem.y)
    with pytest.raises(ValueError, match="8"):
        model.predict(problem.X[:, :5])


def test_get_params_and_set_params() -> None:
    model = AngleRegressor(n_hidden=7, trainer="lbfgs", seed=3)
    params = model.get_params()
    assert params["n_hidden"] == 7 and params["trainer"] == "lbfgs" and params["seed"] == 3
    clone = AngleRegressor(**params)
    assert clone.get_params() == params
    assert model.set_params(n_hidden=4) is model and model.n_hidden == 4
    with pytest.raises(ValueError, match="invalid parameter"):
        model.set_params(hidden=3)
    assert "n_hidden=4" in repr(model) and "mu0" not in repr(model)
    assert not [k for k in vars(AngleRegressor()) if k.endswith("_")]  # nothing fitted in __init__


def test_num_threads_is_restored(problem: Problem) -> None:
    import torch

    before = torch.get_num_threads()
    other = 2 if before == 1 else 1
    seen: list[int] = []
    AngleRegressor(trainer="adam", max_iter=2, num_threads=other).fit(
        problem.X, problem.y, callback=lambda info: seen.append(torch.get_num_threads())
    )
    assert seen == [other, other] and torch.get_num_threads() == before
    with pytest.raises(TrainingCancelled):
        AngleRegressor(max_iter=3, num_threads=other).fit(problem.X, problem.y, callback=lambda info: False)
    assert torch.get_num_threads() == before
