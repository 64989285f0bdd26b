"""Tests of cosim.gp: the RBF Gaussian-process speed model, its LOO-CV fit and forecasts."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.optimize import minimize

from cosim.gp import (
    FitStatus,
    GPFitOptions,
    GPFitter,
    GPModel,
    fit_gp,
    fit_gp_batch,
    forecast,
    loo_objective,
)

TIMES_S = np.array([-0.4, -0.3, -0.2, -0.1, 0.0])
HORIZON_S = np.arange(1, 9) * 0.1
MEANS = ("zero", "centred", "linear")


# ---------------------------------------------------------------------------------------------
# realistic speed windows


def driveline_trace(
    u_of_t, duration_s: float, v0_mps: float = 27.0, f_bw: float = 10.0
) -> tuple[np.ndarray, np.ndarray]:
    """Speeds of one vehicle with a' = f (u - a), v >= 0, sampled every 0.1 s (1 ms Euler)."""
    dt = 1e-3
    n = round(duration_s / dt)
    v, a = v0_mps, 0.0
    times, speeds = [], []
    for k in range(n + 1):
        t = k * dt
        if k % 100 == 0:
            times.append(t)
            speeds.append(v)
        a += dt * f_bw * (u_of_t(t) - a)
        v = max(v + dt * a, 0.0)
        if v == 0.0 and a < 0.0:
            a = 0.0
    return np.array(times), np.array(speeds)


def window(speeds: np.ndarray, end_index: int) -> np.ndarray:
    return speeds[end_index - 4 : end_index + 1].copy()


def _braking_speeds() -> np.ndarray:
    _, v = driveline_trace(lambda t: -4.0 if t >= 1.0 else 0.0, 6.0)
    return v


def _accel_speeds() -> np.ndarray:
    _, v = driveline_trace(lambda t: 3.0 if t >= 1.0 else 0.0, 4.0, v0_mps=10.0)
    return v


def realistic_windows() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    braking = _braking_speeds()
    accel = _accel_speeds()
    return {
        "constant": np.full(5, 27.0),
        "braking_onset": window(braking, 13),  # the -4 m/s^2 step at 1.0 s, lagged by f
        "braking_steady": window(braking, 30),
        "noisy": 27.0 + rng.normal(0.0, 0.05, 5),
        "noisy_braking": window(braking, 25) + rng.normal(0.0, 0.03, 5),
        "accelerating": window(accel, 20),
        "standstill": np.zeros(5),
    }


# ---------------------------------------------------------------------------------------------
# predictions against scikit-learn


def _sklearn():
    """scikit-learn's GP module (an optional oracle: the tests that use it skip without it)."""
    return pytest.importorskip("sklearn.gaussian_process")


def _sklearn_latent(t, y, gamma, noise, signal, tq):
    skgp = _sklearn()
    ConstantKernel, RBF, WhiteKernel = (skgp.kernels.ConstantKernel, skgp.kernels.RBF,
                                        skgp.kernels.WhiteKernel)
    GaussianProcessRegressor = skgp.GaussianProcessRegressor
    kernel = ConstantKernel(signal**2, "fixed") * RBF(gamma, "fixed") + WhiteKernel(
        noise**2, "fixed"
    )
    gpr = GaussianProcessRegressor(kernel, optimizer=None, alpha=0.0, normalize_y=False)
    gpr.fit(t[:, None], y)
    mean, cov = gpr.predict(tq[:, None], return_cov=True)
    _, std = gpr.predict(tq[:, None], return_std=True)
    # the WhiteKernel adds noise^2 to k(t*, t*): remove it to get the latent quantities
    return mean, std**2 - noise**2, cov - noise**2 * np.eye(tq.size)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("mean", MEANS)
def test_predict_matches_sklearn(seed: int, mean: str) -> None:
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(-0.5, 0.0, 5))
    v = 20.0 + rng.normal(0.0, 1.0, 5)
    gamma, noise, signal = rng.uniform(0.1, 3.0), rng.uniform(0.01, 0.5), rng.uniform(0.5, 2.0)
    tq = np.sort(rng.uniform(-0.6, 1.0, 7))
    model = GPModel(t, v, gamma_s=gamma, noise_mps=noise, signal_mps=signal, mean=mean)
    # the same mean function by hand
    if mean == "zero":
        m_train, m_query = np.zeros(5), np.zeros(7)
    elif mean == "centred":
        m_train, m_query = np.full(5, v.mean()), np.full(7, v.mean())
    else:
        c1, c0 = np.polyfit(t, v, 1)
        m_train, m_query = c0 + c1 * t, c0 + c1 * tq
    sk_mean, sk_var, sk_cov = _sklearn_latent(t, v - m_train, gamma, noise, signal, tq)
    mu, std = model.predict(tq)
    np.testing.assert_allclose(mu, sk_mean + m_query, rtol=0, atol=1e-9)
    np.testing.assert_allclose(std**2, sk_var, rtol=0, atol=1e-9)
    np.testing.assert_allclose(model.cov(tq), sk_cov, rtol=0, atol=1e-9)
    # forecast() returns the same mean and std
    f_mu, f_std, _ = forecast(model, tq, 0.0)
    np.testing.assert_allclose(f_mu, mu, rtol=0, atol=1e-12)
    np.testing.assert_allclose(f_std, std, rtol=0, atol=1e-12)


def test_predict_with_alpha_as_noise_matches_sklearn() -> None:
    """sklearn's alpha adds noise to the training diagonal only: its std is then latent."""
    skgp = _sklearn()
    rng = np.random.default_rng(11)
    v = rng.normal(0.0, 1.0, 5)
    model = GPModel(TIMES_S, v, gamma_s=0.7, noise_mps=0.2, mean="zero")
    kernels = skgp.kernels
    gpr = skgp.GaussianProcessRegressor(kernels.ConstantKernel(1.0, "fixed")
                                        * kernels.RBF(0.7, "fixed"),
                                   optimizer=None, alpha=0.2**2)  # fmt: skip
    gpr.fit(TIMES_S[:, None], v)
    sk_mu, sk_std = gpr.predict(HORIZON_S[:, None], return_std=True)
    mu, std = model.predict(HORIZON_S)
    np.testing.assert_allclose(mu, sk_mu, atol=1e-9, rtol=0)
    np.testing.assert_allclose(std, sk_std, atol=1e-9, rtol=0)


# ---------------------------------------------------------------------------------------------
# the LOO objective


def _explicit_loo(t, v, gamma, noise, signal, mean):
    """Refit on 4 points, log density of the 5th (latent variance + noise^2), summed."""
    if mean == "zero":
        y = v.copy()
    elif mean == "centred":
        y = v - v.mean()
    else:
        c1, c0 = np.polyfit(t, v, 1)
        y = v - (c0 + c1 * t)
    total = 0.0
    for i in range(t.size):
        keep = np.arange(t.size) != i
        m = GPModel(t[keep], y[keep], gamma_s=gamma, noise_mps=noise, signal_mps=signal,
                    mean="zero")  # fmt: skip
        mu, std = m.predict(t[i])
        var = float(std) ** 2 + noise**2
        total += -0.5 * math.log(2 * math.pi * var) - (y[i] - float(mu)) ** 2 / (2 * var)
    return total


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("mean", MEANS)
def test_loo_closed_form_equals_explicit_refits(seed: int, mean: str) -> None:
    rng = np.random.default_rng(100 + seed)
    v = 25.0 + np.cumsum(rng.normal(0.0, 0.2, 5))
    gamma, noise, signal = rng.uniform(0.1, 2.0), rng.uniform(0.02, 0.5), rng.uniform(0.5, 2.0)
    expected = _explicit_loo(TIMES_S, v, gamma, noise, signal, mean)
    val2, _ = loo_objective(TIMES_S, v, [gamma, noise], mean=mean, signal_mps=signal)
    val3, _ = loo_objective(TIMES_S, v, [gamma, noise, signal], mean=mean)
    assert abs(float(val2) - expected) < 1e-10 * max(1.0, abs(expected))
    assert abs(float(val3) - expected) < 1e-10 * max(1.0, abs(expected))


def test_loo_batched_equals_single() -> None:
    rng = np.random.default_rng(5)
    v = 20 + rng.normal(0, 0.3, (6, 5))
    params = np.exp(rng.uniform(-1, 1, (6, 2)))
    vals, grads = loo_objective(TIMES_S, v, params)
    for b in range(6):
        val, grad = loo_objective(TIMES_S, v[b], params[b])
        assert vals[b] == pytest.approx(float(val), rel=1e-13)
        np.testing.assert_allclose(grads[b], grad, rtol=1e-12, atol=1e-13)


def _central(v: np.ndarray, x: np.ndarray, j: int, h: float, mean: str) -> float:
    e = np.zeros(x.size)
    e[j] = h
    up, _ = loo_objective(TIMES_S, v, np.exp(x + e), mean=mean)
    dn, _ = loo_objective(TIMES_S, v, np.exp(x - e), mean=mean)
    return (float(up) - float(dn)) / (2 * h)


@pytest.mark.parametrize("mean", MEANS)
@pytest.mark.parametrize("p", [2, 3])
def test_gradient_matches_central_differences(mean: str, p: int) -> None:
    rng = np.random.default_rng(p * 10 + len(mean))
    for _ in range(3):
        v = 25.0 + np.cumsum(rng.normal(0.0, 0.3, 5))
        x = np.log([rng.uniform(0.1, 3.0), rng.uniform(0.01, 0.5), rng.uniform(0.5, 2.0)][:p])
        _, grad = loo_objective(TIMES_S, v, np.exp(x), mean=mean)

        # Richardson-extrapolated central differences (truncation O(h^4))
        fd = np.array(
            [(4 * _central(v, x, j, 1e-4, mean) - _central(v, x, j, 2e-4, mean)) / 3
             for j in range(p)]
        )  # fmt: skip
        np.testing.assert_allclose(grad, fd, rtol=1e-7, atol=1e-7)


# ---------------------------------------------------------------------------------------------
# the fit


def _grid_max(v: np.ndarray, mean: str = "centred", learn_signal: bool = False, m: int = 160):
    opts = GPFitOptions()
    axes = [np.geomspace(*opts.gamma_bounds_s, m), np.geomspace(*opts.noise_bounds_mps, m)]
    if learn_signal:
        axes = [np.geomspace(*b, 40) for b in
                (opts.gamma_bounds_s, opts.noise_bounds_mps, opts.signal_bounds_mps)]  # fmt: skip
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))
    vals, _ = loo_objective(TIMES_S, v, grid, mean=mean)
    return float(np.max(vals))


@pytest.mark.parametrize("name", list(realistic_windows()))
@pytest.mark.parametrize("mean", ["centred", "linear"])
def test_fit_at_least_as_good_as_grid_search(name: str, mean: str) -> None:
    v = realistic_windows()[name]
    model = fit_gp(TIMES_S, v, mean=mean)
    assert model.fit_ok
    assert model.fit_status in (FitStatus.CONVERGED, FitStatus.STALLED)
    ours, _ = loo_objective(TIMES_S, v, [model.gamma_s, model.noise_mps], mean=mean)
    assert float(ours) >= _grid_max(v, mean) - 1e-6
    # inside the bounds
    opts = GPFitOptions()
    assert opts.gamma_bounds_s[0] <= model.gamma_s <= opts.gamma_bounds_s[1]
    assert opts.noise_bounds_mps[0] <= model.noise_mps <= opts.noise_bounds_mps[1]


@pytest.mark.parametrize("name", ["braking_onset", "noisy", "accelerating"])
def test_fit_with_learned_signal_beats_3d_grid(name: str) -> None:
    v = realistic_windows()[name]
    model = fit_gp(TIMES_S, v, learn_signal=True)
    ours, _ = loo_objective(TIMES_S, v, list(model.params))
    assert float(ours) >= _grid_max(v, learn_signal=True) - 1e-6


def test_fit_matches_scipy_lbfgsb_on_a_well_posed_window() -> None:
    v = realistic_windows()["noisy_braking"]
    model = fit_gp(TIMES_S, v)
    opts = GPFitOptions()
    bounds = np.log([opts.gamma_bounds_s, opts.noise_bounds_mps])

    def neg(x: np.ndarray) -> tuple[float, np.ndarray]:
        val, g = loo_objective(TIMES_S, v, np.exp(x))
        return -float(val), -g

    x0 = np.log([model.gamma_s, model.noise_mps]) + 0.3
    res = minimize(neg, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"ftol": 1e-15, "gtol": 1e-10})  # fmt: skip
    ours, _ = loo_objective(TIMES_S, v, [model.gamma_s, model.noise_mps])
    assert float(ours) >= -res.fun - 1e-8
    np.testing.assert_allclose(np.log(model.params[:2]), res.x, atol=1e-4)


def test_plain_warm_started_cg_is_local_and_the_seed_grid_fixes_it() -> None:
    """The LOO objective of 5 samples can be bimodal: a local CG from a poor start stays put."""
    v = realistic_windows()["noisy"]
    best = _grid_max(v)
    plain = fit_gp(TIMES_S, v, init=(20.0, 0.05), grid_points=None)
    seeded = fit_gp(TIMES_S, v, init=(20.0, 0.05))
    plain_val, _ = loo_objective(TIMES_S, v, plain.params[:2])
    seeded_val, _ = loo_objective(TIMES_S, v, seeded.params[:2])
    assert float(seeded_val) >= best - 1e-6
    assert float(plain_val) < best - 0.1  # a different, worse local optimum


def test_warm_start_from_the_optimum_needs_no_iteration() -> None:
    v = realistic_windows()["braking_onset"]
    first = fit_gp(TIMES_S, v)
    again = fit_gp(TIMES_S, v, init=first)
    assert again.fit_iterations == 0
    np.testing.assert_allclose(again.params, first.params, rtol=1e-12)


# ---------------------------------------------------------------------------------------------
# behaviour


def test_constant_speed_forecasts_that_speed_with_small_std() -> None:
    for speed in (27.0, 0.0, 13.4):
        model = fit_gp(TIMES_S, np.full(5, speed))
        mu, std, pos = forecast(model, HORIZON_S, 100.0)
        np.testing.assert_allclose(mu, speed, rtol=0, atol=1e-9)
        assert np.all(std < 0.01)
        np.testing.assert_allclose(pos, 100.0 + speed * HORIZON_S, rtol=0, atol=1e-9)
        # the optimum of constant data is at the bounds: longest length-scale, least noise
        assert model.gamma_s == GPFitOptions().gamma_bounds_s[1]
        assert model.noise_mps == GPFitOptions().noise_bounds_mps[0]


def test_linear_mean_tracks_a_steady_deceleration() -> None:
    braking = _braking_speeds()
    end = 30  # 2 s after the -4 m/s^2 step: the driveline transient is over
    model = fit_gp(TIMES_S, window(braking, end), mean="linear")
    truth = braking[end + 1 : end + 8]  # the next 0.7 s
    mu, std = model.predict(HORIZON_S[:7])
    assert np.max(np.abs(mu - truth)) < 0.01
    assert model.mean_coefficients[1] == pytest.approx(-4.0, abs=0.01)


def test_centred_mean_reverts_under_steady_deceleration() -> None:
    """The documented default behaviour: the trend is continued over the horizon, slightly
    under-predicting the drop, and the far forecast reverts to the sample mean."""
    braking = _braking_speeds()
    end = 30
    v = window(braking, end)
    truth = braking[end + 1 : end + 8]
    centred = fit_gp(TIMES_S, v)
    assert 3.0 < centred.gamma_s < 10.0
    err = centred.predict(HORIZON_S[:7])[0] - truth
    assert np.all(err > 0)  # under-predicts the speed drop ...
    assert np.all(np.diff(err) > 0)  # ... increasingly with the horizon
    assert err[0] < 0.005
    assert 0.01 < err[-1] < 0.1  # 0.04 m/s at 0.7 s for -4 m/s^2
    far_mu, _ = centred.predict(1e3)
    assert float(far_mu) == pytest.approx(v.mean(), abs=1e-9)  # and reverts to the sample mean


@pytest.mark.parametrize("name", ["braking_onset", "noisy", "accelerating", "noisy_braking"])
@pytest.mark.parametrize("mean", MEANS)
def test_std_grows_with_horizon(name: str, mean: str) -> None:
    model = fit_gp(TIMES_S, realistic_windows()[name], mean=mean)
    _, std = model.predict(np.arange(0, 9) * 0.1)
    assert np.all(np.diff(std) > 0)


@pytest.mark.parametrize("mean", MEANS)
def test_position_equals_numeric_integral_of_mean(mean: str) -> None:
    v = realistic_windows()["braking_onset"]
    model = fit_gp(TIMES_S, v, mean=mean)
    queries = np.array([0.0, 0.05, 0.3, 0.8, 2.5, -0.2])
    pos = model.position(12.5, queries)
    for q, p in zip(queries, pos, strict=True):
        integral, _ = quad(lambda s: float(model.predict(s)[0]), 0.0, q, epsabs=1e-13, epsrel=1e-13)
        assert p == pytest.approx(12.5 + integral, abs=1e-9)
    _, _, pos_f = forecast(model, queries, 12.5)
    np.testing.assert_allclose(pos_f, pos, rtol=0, atol=1e-12)
    assert model.position(12.5, 0.3).shape == ()


DEGENERATE = {
    "zeros": np.zeros(5),
    "constant": np.full(5, 31.0),
    "huge_constant": np.full(5, 1e300),
    "tiny": np.array([1e-300, 2e-300, 0.0, 5e-301, 1e-300]),
    "alternating_1e6": np.array([1e6, -1e6, 1e6, -1e6, 1e6]),
    "ramp_1e8": np.linspace(1e8, 2e8, 5),
    "step": np.array([0.0, 0.0, 0.0, 0.0, 30.0]),
    "overflow": np.array([0.0, 1e200, 0.0, -1e200, 0.0]),
}


@pytest.mark.parametrize("name", list(DEGENERATE))
@pytest.mark.parametrize("mean", MEANS)
@pytest.mark.parametrize("learn_signal", [False, True])
def test_degenerate_inputs_never_raise(name: str, mean: str, learn_signal: bool) -> None:
    v = DEGENERATE[name]
    model = fit_gp(TIMES_S, v, mean=mean, learn_signal=learn_signal)
    model.forecast(HORIZON_S, 0.0)
    batch = fit_gp_batch(TIMES_S, np.stack([v, np.full(5, 20.0)]), mean=mean,
                         learn_signal=learn_signal)  # fmt: skip
    assert batch.ok[1]
    assert bool(batch.ok[0]) == model.fit_ok
    opts = GPFitOptions(learn_signal=learn_signal)
    lo, hi = opts.log_bounds()
    assert np.all(np.log(batch.params) >= lo - 1e-12) and np.all(np.log(batch.params) <= hi + 1e-12)
    if model.fit_ok:
        assert np.isfinite(batch.loo_log_prob[0])


def test_numerical_trouble_keeps_the_init_and_is_flagged() -> None:
    v = DEGENERATE["overflow"]
    model = fit_gp(TIMES_S, v, init=(0.7, 0.2), mean="zero")
    assert not model.fit_ok
    assert model.fit_status == FitStatus.FALLBACK
    assert model.params[:2] == (0.7, 0.2)
    batch = fit_gp_batch(TIMES_S, np.stack([np.full(5, 3.0), v, v]), [[1.0, 0.1], [0.7, 0.2],
                         [0.3, 0.05]], mean="zero")  # fmt: skip
    np.testing.assert_array_equal(batch.ok, [True, False, False])
    np.testing.assert_allclose(batch.params[1:], [[0.7, 0.2], [0.3, 0.05]])
    assert np.isnan(batch.loo_log_prob[1])
    # constant speeds are not trouble
    assert fit_gp(TIMES_S, np.zeros(5)).fit_ok


def test_validation_errors_name_the_argument() -> None:
    with pytest.raises(ValueError, match="speeds_mps"):
        fit_gp(TIMES_S, np.ones(4))
    with pytest.raises(ValueError, match="speeds_mps"):
        fit_gp(TIMES_S, [1.0, 2.0, np.nan, 3.0, 4.0])
    with pytest.raises(ValueError, match="times_s"):
        fit_gp([0.0, np.inf, 1.0, 2.0, 3.0], np.ones(5))
    with pytest.raises(ValueError, match="times_s"):
        fit_gp(np.zeros((5, 1)), np.ones(5))
    with pytest.raises(ValueError, match="init"):
        fit_gp(TIMES_S, np.ones(5), init=(1.0, -0.1))
    with pytest.raises(ValueError, match="init_params"):
        fit_gp_batch(TIMES_S, np.ones((3, 5)), np.ones((2, 2)))
    with pytest.raises(ValueError, match="speeds_mps"):
        fit_gp_batch(TIMES_S, np.ones(5))
    with pytest.raises(ValueError, match="gamma_bounds_s"):
        fit_gp(TIMES_S, np.ones(5), gamma_bounds_s=(1.0, 0.1))
    with pytest.raises(ValueError, match="mean"):
        fit_gp(TIMES_S, np.ones(5), mean="quadratic")
    with pytest.raises(TypeError, match="gama_bounds_s"):
        fit_gp(TIMES_S, np.ones(5), gama_bounds_s=(1.0, 2.0))
    with pytest.raises(ValueError, match="gamma_s"):
        GPModel(TIMES_S, np.ones(5), gamma_s=0.0, noise_mps=0.1)
    with pytest.raises(ValueError, match="noise_mps"):
        GPModel(TIMES_S, np.ones(5), gamma_s=1.0, noise_mps=-1.0)
    model = GPModel(TIMES_S, np.ones(5), gamma_s=1.0, noise_mps=0.1)
    with pytest.raises(ValueError, match="times_s"):
        model.predict([0.1, np.nan])


def test_model_is_immutable_and_picklable() -> None:
    speeds = realistic_windows()["braking_onset"]
    times = TIMES_S.copy()
    model = fit_gp(times, speeds)
    given = GPModel(times, speeds, gamma_s=1.0, noise_mps=0.1)
    fit_gp_batch(times, speeds[None, :])
    assert times.flags.writeable and speeds.flags.writeable  # the caller's arrays are untouched
    assert not given.times_s.flags.writeable and not given.speeds_mps.flags.writeable
    with pytest.raises(AttributeError):
        model.gamma_s = 3.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        model.speeds_mps[0] = 1.0
    clone = pickle.loads(pickle.dumps(model))
    assert clone.params == model.params
    np.testing.assert_allclose(clone.forecast(HORIZON_S, 1.0), model.forecast(HORIZON_S, 1.0),
                               rtol=1e-12, atol=1e-12)  # fmt: skip
    assert (model.mean, model.times_s.shape) == ("centred", (5,))


# ---------------------------------------------------------------------------------------------
# batch = row by row


def test_batch_equals_row_by_row() -> None:
    """Bit for bit, not to a tolerance: a vehicle's GP must be a function of its own samples
    only, whatever other vehicles beacon at the same instant (else adding a vehicle, or a
    random beacon phase, would change another vehicle's forecasts). The fit is row-wise by
    construction (elementwise operations, per-matrix gufuncs, per-row reductions); the only
    shape-dependent step was BLAS's choice of kernel for 2-D products, which is avoided. A
    tolerance would have to be derived from the LOO objective's flatness (a last-bit change of
    the data moved an optimum by 1.8e-8 relative, its forecast by 2.4e-9 m/s), and would hide
    any real coupling between rows."""
    rng = np.random.default_rng(21)
    braking, accel = _braking_speeds(), _accel_speeds()
    rows = [window(braking, k) for k in (8, 11, 12, 14, 20, 40)]
    rows += [window(accel, k) for k in (10, 12, 30)]
    rows += [27.0 + rng.normal(0, 0.05, 5), np.zeros(5), np.full(5, 25.0)]
    speeds = (
        np.stack(rows) + rng.normal(0.0, 0.01, (len(rows), 5)) * (np.arange(len(rows)) % 2)[:, None]
    )
    init = np.exp(rng.uniform(np.log([0.1, 0.002]), np.log([10.0, 0.5]), (len(rows), 2)))
    order = rng.permutation(len(rows))
    for mean in MEANS:
        batch = fit_gp_batch(TIMES_S, speeds, init, mean=mean)
        shuffled = fit_gp_batch(TIMES_S, speeds[order], init[order], mean=mean)
        fitter = GPFitter(TIMES_S, mean=mean)
        for b in range(len(rows)):
            single = fit_gp(TIMES_S, speeds[b], init=tuple(init[b]), mean=mean)
            np.testing.assert_array_equal(batch.params[b], single.params[:2])
            assert int(batch.status[b]) == single.fit_status
            for got, want in zip(batch.model(b).forecast(HORIZON_S, 3.0),
                                 single.forecast(HORIZON_S, 3.0), strict=True):
                np.testing.assert_array_equal(got, want)
            np.testing.assert_array_equal(fitter.fit(speeds[b], init[b]).params, single.params)
        np.testing.assert_array_equal(shuffled.params, batch.params[order])
        assert batch.ok.all()


def test_batch_equals_row_by_row_with_learned_signal() -> None:
    windows = realistic_windows()
    speeds = np.stack([windows[k] for k in ("braking_onset", "noisy", "accelerating", "constant")])
    init = np.array([[1.0, 0.1, 1.0], [0.5, 0.02, 0.3], [3.0, 0.01, 2.0], [20.0, 1e-3, 0.01]])
    batch = fit_gp_batch(TIMES_S, speeds, init, learn_signal=True)
    for b in range(len(speeds)):
        single = fit_gp(TIMES_S, speeds[b], init=tuple(init[b]), learn_signal=True)
        np.testing.assert_allclose(batch.params[b], single.params, rtol=1e-6, atol=0)
        assert batch.signal_mps[b] == single.signal_mps


def test_empty_batch() -> None:
    fit = fit_gp_batch(TIMES_S, np.zeros((0, 5)))
    assert len(fit) == 0 and fit.params.shape == (0, 2) and fit.ok.shape == (0,)


def test_batch_model_matches_a_freshly_built_model() -> None:
    v = np.stack(list(realistic_windows().values()))
    batch = fit_gp_batch(TIMES_S, v)
    for b in range(len(batch)):
        fresh = GPModel(TIMES_S, v[b], *batch.model(b).params)
        np.testing.assert_allclose(
            batch.model(b).forecast(HORIZON_S, 0.0),
            fresh.forecast(HORIZON_S, 0.0),
            rtol=1e-10,
            atol=1e-10,
        )


def test_batch_warm_start_sequence_is_stable() -> None:
    """Fitting a moving window with warm starts, as the simulator does, converges every row."""
    braking = _braking_speeds()
    accel = _accel_speeds()
    fitter = GPFitter(TIMES_S)
    prev = None
    for end in range(4, 40):
        speeds = np.stack([window(braking, end), window(accel, end)])
        fit = fitter.fit_batch(speeds, prev)
        assert fit.ok.all()
        assert np.all(np.isin(fit.status, [FitStatus.CONVERGED, FitStatus.STALLED]))
        prev = fit.params


def test_large_batch_uses_the_running_rows_only_and_matches_rows() -> None:
    """The objective is evaluated on the running rows only (a large batch, few rows still
    running): the same results as row by row."""
    braking = _braking_speeds()
    varying = np.stack([window(braking, k) for k in range(9, 19)])
    speeds = np.concatenate([np.full((70, 5), 27.0), varying])
    init = np.tile([20.0, 1e-3], (80, 1))
    batch = fit_gp_batch(TIMES_S, speeds, init)
    assert batch.ok.all()
    for b in (0, 70, 75, 79):
        single = fit_gp(TIMES_S, speeds[b], init=tuple(init[b]))
        np.testing.assert_allclose(batch.params[b], single.params[:2], rtol=1e-6, atol=0)


def test_max_iter_stops_early_with_valid_parameters() -> None:
    v = realistic_windows()["noisy_braking"]
    capped = fit_gp(TIMES_S, v, init=(5.0, 0.5), max_iter=1, grid_points=None)
    full = fit_gp(TIMES_S, v, init=(5.0, 0.5), grid_points=None)
    assert capped.fit_status == FitStatus.MAX_ITER and capped.fit_ok
    assert capped.fit_iterations == 1
    start, _ = loo_objective(TIMES_S, v, [5.0, 0.5])
    mid, _ = loo_objective(TIMES_S, v, capped.params[:2])
    end, _ = loo_objective(TIMES_S, v, full.params[:2])
    assert float(start) < float(mid) <= float(end) + 1e-12


def test_options_are_validated() -> None:
    with pytest.raises(ValueError, match="grid_points"):
        GPFitOptions(grid_points=(1, 5))
    with pytest.raises(ValueError, match="max_iter"):
        GPFitOptions(max_iter=-1)
    with pytest.raises(ValueError, match="noise_bounds_mps"):
        GPFitOptions(noise_bounds_mps=(0.0, 1.0))
    with pytest.raises(ValueError, match="learn_signal"):
        GPFitOptions(learn_signal="yes")  # type: ignore[arg-type]
    opts = GPFitOptions(mean="linear", gamma_bounds_s=[0.1, 5])
    assert opts.gamma_bounds_s == (0.1, 5.0)
    assert fit_gp(TIMES_S, np.arange(5.0), options=opts).mean == "linear"


# ---------------------------------------------------------------------------------------------
# the package's parts: the predictor's hot-path methods, the linear algebra, the optimiser


def _models_for_hot_paths() -> list[GPModel]:
    windows = realistic_windows()
    models = [fit_gp(TIMES_S, windows[k], mean=m)
              for k in ("braking_onset", "noisy", "accelerating") for m in MEANS]  # fmt: skip
    models.append(GPModel(TIMES_S, windows["noisy_braking"], gamma_s=0.3, noise_mps=0.05,
                          signal_mps=2.0, mean="linear"))  # fmt: skip
    models.append(fit_gp_batch(TIMES_S, np.stack([windows["constant"]])).model(0))
    return models


def test_hot_path_methods_agree_with_predict_and_position() -> None:
    """``mean_speed`` and ``speed_and_start`` (the predictor's per-tick calls) give the numbers
    of ``predict``, ``position`` and ``forecast`` (to rounding)."""
    queries = [0.05 + np.arange(21) * 0.1, np.array([0.37]), -0.2 + np.arange(8) * 0.05]
    tol = {"rtol": 1e-13, "atol": 1e-13}
    for model in _models_for_hot_paths():
        for q in queries:
            mean, std = model.predict(q)
            np.testing.assert_allclose(model.mean_speed(q), mean, **tol)
            got_mean, got_std, start = model.speed_and_start(q, 12.5)
            np.testing.assert_allclose(got_mean, mean, **tol)
            np.testing.assert_allclose(got_std, std, **tol)
            assert isinstance(start, float)
            assert start == pytest.approx(float(model.position(12.5, q[0])), rel=1e-14)
            assert start == pytest.approx(float(model.forecast(q, 12.5)[2][0]), rel=1e-14)
        assert model.mean_speed([0.1, 0.2]).shape == (2,)  # array_like is accepted
    model = _models_for_hot_paths()[0]
    with pytest.raises(ValueError, match="times_s"):
        model.mean_speed(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="times_s"):
        model.speed_and_start(np.zeros(0), 0.0)
    with pytest.raises(ValueError, match="times_s"):
        model.speed_and_start(0.3, 0.0)


def test_stacked_linalg_gives_nan_for_a_failing_matrix_and_the_public_result_elsewhere() -> None:
    """numpy's public ``inv`` / ``cholesky`` raise for a whole stack when one matrix fails; the
    wrappers fall back matrix by matrix: NaN there, the stacked call's exact result elsewhere,
    never an exception (also under the fits' ``errstate(all="ignore")``)."""
    from cosim.gp._linalg import cholesky_stacked, inv_stacked

    rng = np.random.default_rng(3)
    x = rng.normal(size=(4, 5, 5))
    spd = x @ np.swapaxes(x, 1, 2) + 0.5 * np.eye(5)
    good = [0, 2]
    singular = spd.copy()
    singular[1] = np.ones((5, 5))  # rank 1: singular and not positive definite
    singular[3] = -spd[3]  # invertible, but negative definite
    nonfinite = spd.copy()
    nonfinite[1, 2, 3] = nonfinite[1, 3, 2] = np.nan
    np.testing.assert_array_equal(inv_stacked(spd), np.linalg.inv(spd))
    np.testing.assert_array_equal(cholesky_stacked(spd), np.linalg.cholesky(spd))
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.inv(singular)
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(singular)
    for errstate in ({}, {"all": "ignore"}):
        with np.errstate(**errstate):
            inv = inv_stacked(singular)
            chol = cholesky_stacked(singular)
            chol_nan = cholesky_stacked(nonfinite)
            inv_nan = inv_stacked(nonfinite)
        assert np.isnan(inv[1]).all() and np.isnan(chol[1]).all() and np.isnan(chol[3]).all()
        np.testing.assert_array_equal(inv[3], np.linalg.inv(singular[3]))
        np.testing.assert_array_equal(inv[good], np.linalg.inv(spd[good]))
        np.testing.assert_array_equal(chol[good], np.linalg.cholesky(spd[good]))
        for b in good:
            np.testing.assert_array_equal(inv[b], np.linalg.inv(spd[b]))
            np.testing.assert_array_equal(chol_nan[b], np.linalg.cholesky(spd[b]))
            np.testing.assert_array_equal(inv_nan[b], np.linalg.inv(spd[b]))
        assert not np.isfinite(chol_nan[1]).all() and not np.isfinite(inv_nan[1]).all()


def test_optimiser_is_generic_and_its_status_codes_are_the_fit_status_codes() -> None:
    """The batched CG minimises any smooth objective in a box (here separable quadratics whose
    minimum lies inside, on a bound, or outside the box), one row per problem; a row whose start
    is not finite is left alone."""
    from cosim.gp.optimise import CGOptions, CGStatus, minimise_batch

    centre = np.array([[0.3, -0.2], [2.0, 0.5], [-3.0, 5.0], [0.0, 0.0]])
    scale = np.array([1.0, 30.0])
    lower, upper = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    calls = []

    def fun(x: np.ndarray, rows: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        calls.append(None if rows is None else rows.copy())
        c = centre[: x.shape[0]]
        f = ((x - c) ** 2 * scale).sum(1)
        g = 2.0 * (x - c) * scale
        if x.shape[0] > 3:
            f[3] = np.inf  # row 3: the objective cannot be evaluated
            g[3] = 0.0
        return f, g

    x0 = np.array([[0.9, 0.9], [-0.5, 0.0], [0.0, 0.0], [0.5, 0.5]])
    res = minimise_batch(fun, x0, lower, upper, options=CGOptions(gtol=1e-9))
    want = np.clip(centre, lower, upper)
    np.testing.assert_allclose(res.x[:3], want[:3], atol=1e-8)
    np.testing.assert_array_equal(res.x[3], x0[3])
    assert res.status.tolist() == [CGStatus.CONVERGED] * 3 + [CGStatus.NOT_FINITE]
    assert calls[0] is None and all(r is not None and not r[3] for r in calls[1:])
    assert res.evaluations[0] >= 2 and res.evaluations[3] == 1 and res.iterations[3] == 0
    # a start that already meets the gradient test: no iteration, no further evaluation
    calls.clear()
    done = minimise_batch(fun, res.x[:3], lower, upper, options=CGOptions(gtol=1e-6))
    assert done.iterations.tolist() == [0, 0, 0] and done.evaluations.tolist() == [1, 1, 1]
    assert len(calls) == 1 and done.x is not res.x
    np.testing.assert_array_equal(done.x, res.x[:3])
    with pytest.raises(ValueError, match="x0"):
        minimise_batch(fun, x0[0], lower, upper)
    with pytest.raises(ValueError, match="max_line_search"):
        CGOptions(max_line_search=0)
    assert {s.name: int(s) for s in CGStatus} == {
        "CONVERGED": FitStatus.CONVERGED, "MAX_ITER": FitStatus.MAX_ITER,
        "STALLED": FitStatus.STALLED, "NOT_FINITE": FitStatus.FALLBACK,
    }  # fmt: skip


def test_gp_package_imports_flow_one_way_and_the_optimiser_knows_no_gp() -> None:
    """model <- loo <- fitter -> optimise, no cycle; the optimiser imports nothing of cosim;
    only numpy's public linear algebra is used."""
    import ast
    import pathlib

    import cosim.gp

    root = pathlib.Path(cosim.gp.__file__).parent
    deps: dict[str, set[str]] = {}
    for path in root.glob("*.py"):
        source = path.read_text()
        assert "_umath_linalg" not in source, path.name
        tree = ast.parse(source)
        deps[path.stem] = {node.module.split(".")[0] for node in ast.walk(tree)
                           if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module}
    assert deps["optimise"] == set() and deps["_linalg"] == set()
    assert deps["model"] == {"_linalg"} and deps["loo"] == {"_linalg", "model"}
    assert deps["fitter"] == {"_linalg", "loo", "model", "optimise"}
    visiting: set[str] = set()

    def acyclic(mod: str) -> bool:
        if mod in visiting:
            return False
        visiting.add(mod)
        ok = all(acyclic(d) for d in deps[mod] if d != "__init__")
        visiting.discard(mod)
        return ok

    assert all(acyclic(m) for m in deps)


def test_scenario_gtol_reaches_the_platoon_fits() -> None:
    """``gp.gtol`` is the senders' fit tolerance: the platoon's fit equals a direct fit with
    that ``gtol`` (the seed grid off, so only the CG moves the start), a loose tolerance stops
    elsewhere than a tight one, and bad values name the key."""
    from cosim import ConfigError, Scenario
    from cosim.parts.sender import GPFits, Sender

    v = np.array([20.0, 20.3, 20.1, 20.6, 20.4])
    start = (1.0, 0.1)

    def fitted(gtol: float) -> tuple[float, ...]:
        cfg = Scenario().with_overrides({"gp.gtol": gtol, "gp.seed_grid": False}).gp
        fits = GPFits(cfg, 0.1)
        s = Sender(1, 7, 0.1, 20.0, fits)
        s.samples = v
        s.gp_params = (*start, 1.0)
        fits.schedule(0, s)
        fits.fit_due(0)
        return s.gp_params[:2]

    times = (np.arange(5.0) - 4.0) * 0.1
    direct = {g: tuple(float(x) for x in fit_gp(times, v, init=start, gtol=g,
                                                 grid_points=None).params[:2])
              for g in (1e-5, 0.5)}
    tight, loose = fitted(1e-5), fitted(0.5)
    assert tight == direct[1e-5]
    assert loose == direct[0.5]
    assert tight != loose
    with pytest.raises(ConfigError, match="gp.gtol"):
        Scenario().with_overrides({"gp.gtol": 0.0})
