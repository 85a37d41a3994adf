"""Sensor/DAQ model: each effect does what a user of the simulated data relies on.

Expected values come from the statistics of the effect (noise, quantization, dropouts) or
from the analytic response of a 2nd-order Butterworth filter, not from earlier output.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import optimize, signal

from airbrake_diag.errors import ScenarioError
from airbrake_diag.sim.sensors import SensorSpec, lowpass_sos, measure


def rng(seed=0):
    return np.random.default_rng(seed)


def uniform(duration_s, rate_hz):
    n = int(round(duration_s * rate_hz)) + 1
    return np.arange(n) / rate_hz


def sine_amplitude(t, y, freq_hz):
    """Least-squares amplitude of the ``freq_hz`` component of y (with an offset)."""
    w = 2.0 * np.pi * freq_hz * t
    basis = np.column_stack([np.sin(w), np.cos(w), np.ones_like(t)])
    (a, b, _), *_ = np.linalg.lstsq(basis, y, rcond=None)
    return math.hypot(a, b)


# ---------------------------------------------------------------------------- resampling
def test_ideal_sensor_returns_the_signal_on_its_own_grid():
    t = uniform(2.0, 1000.0)
    x = np.sin(2 * np.pi * 3.0 * t) * 5e5 + 7e5
    out = measure(t, x, SensorSpec(rate_hz=1000.0), rng())
    np.testing.assert_array_equal(out.t_s, t)
    np.testing.assert_array_equal(out.values, x)
    assert out.n_missing == 0 and out.n_scheduled == len(t)


def test_resampling_is_a_causal_zero_order_hold():
    t = uniform(1.0, 1000.0)
    x = t.copy()                      # the signal is its own time stamp
    out = measure(t, x, SensorSpec(rate_hz=300.0), rng())
    np.testing.assert_allclose(out.t_s, np.arange(301) / 300.0, rtol=0, atol=1e-12)
    assert out.t_s[-1] <= t[-1]
    # each reading is the latest input sample at or before its time: no look-ahead
    expected = np.floor(out.t_s * 1000.0 + 1e-6) / 1000.0
    np.testing.assert_allclose(out.values, expected, rtol=0, atol=1e-12)
    assert np.all(out.values <= out.t_s + 1e-12)
    assert np.all(out.t_s - out.values < 1e-3)


# -------------------------------------------------------------------- noise, quantization
def test_noise_has_the_requested_std_and_no_mean():
    std = 2.0
    out = measure(np.array([0.0, 200.0]), np.array([100.0, 100.0]),
                  SensorSpec(rate_hz=1000.0, noise_std=std), rng(1))
    n = out.n_delivered
    assert n == 200_001
    assert np.std(out.values) == pytest.approx(std, rel=0.02)
    assert abs(np.mean(out.values) - 100.0) < 5.0 * std / math.sqrt(n)


def test_quantization_puts_readings_on_the_grid_with_uniform_error():
    q = 0.25
    t = uniform(10.0, 1000.0)
    x = 1.0 * t                       # ramp across 40 quanta
    out = measure(t, x, SensorSpec(quantum=q), rng())
    steps = out.values / q
    np.testing.assert_allclose(steps, np.round(steps), rtol=0, atol=1e-9)
    err = out.values - x
    assert np.max(np.abs(err)) <= q / 2 + 1e-12
    # the error of rounding a slowly varying signal is uniform on [-q/2, q/2]: std q/sqrt(12)
    assert np.std(err) == pytest.approx(q / math.sqrt(12.0), rel=0.03)


def test_noisy_readings_are_still_quantized():
    q = 0.5
    out = measure(np.array([0.0, 1.0]), np.array([3.1, 3.1]),
                  SensorSpec(noise_std=1.0, quantum=q), rng(2))
    steps = out.values / q
    np.testing.assert_allclose(steps, np.round(steps), rtol=0, atol=1e-9)
    assert len(np.unique(out.values)) > 3


def test_bias_offsets_every_reading():
    t = uniform(1.0, 1000.0)
    x = 5e5 + 1e5 * np.sin(2 * np.pi * t)
    out = measure(t, x, SensorSpec(bias=-3500.0), rng())
    np.testing.assert_allclose(out.values - x, -3500.0, rtol=0, atol=1e-9)


def test_bias_is_added_before_quantization():
    out = measure(np.array([0.0, 1.0]), np.zeros(2), SensorSpec(bias=0.3, quantum=1.0), rng())
    np.testing.assert_array_equal(out.values, 0.0)


# ------------------------------------------------------------------------------ low-pass
def bilinear_butterworth_gain(f_hz, fc_hz, fs_hz, order=2):
    """|H| of a digital Butterworth designed by the pre-warped bilinear transform."""
    ratio = math.tan(math.pi * f_hz / fs_hz) / math.tan(math.pi * fc_hz / fs_hz)
    return 1.0 / math.sqrt(1.0 + ratio ** (2 * order))


@pytest.mark.parametrize("fs_hz", [1000.0, 10000.0])
def test_20hz_lowpass_attenuates_a_100hz_sine_as_designed(fs_hz):
    t = uniform(2.0, fs_hz)
    x = np.sin(2 * np.pi * 100.0 * t)
    out = measure(t, x, SensorSpec(rate_hz=fs_hz, lowpass_hz=20.0), rng())
    late = out.t_s >= 1.0             # transient (time constant ~ 1/(2 pi 20 Hz)) long gone
    gain = sine_amplitude(out.t_s[late], out.values[late], 100.0)
    expected = bilinear_butterworth_gain(100.0, 20.0, fs_hz)
    # the same number from the filter's own frequency response
    _, h = signal.sosfreqz(lowpass_sos(20.0, fs_hz), worN=[100.0], fs=fs_hz)
    assert abs(h[0]) == pytest.approx(expected, rel=1e-9)
    assert gain == pytest.approx(expected, rel=0.005)
    # about (20/100)^2 for a 2nd-order filter: -28 dB
    assert 0.03 < gain < 0.045


def test_lowpass_passes_dc_unchanged():
    t = uniform(1.0, 1000.0)
    out = measure(t, np.full(t.shape, 6.9e5), SensorSpec(lowpass_hz=20.0), rng())
    np.testing.assert_allclose(out.values, 6.9e5, rtol=1e-12)


def test_lowpass_lag_and_overshoot_on_a_step():
    fs = 10000.0
    t = uniform(1.5, fs)
    step_at = 0.5
    x = np.where(t >= step_at, 1.0, 0.0)
    out = measure(t, x, SensorSpec(rate_hz=fs, lowpass_hz=20.0), rng())
    before = out.t_s < step_at
    np.testing.assert_array_equal(out.values[before], 0.0)   # causal: nothing before the step
    # analog 2nd-order Butterworth (zeta = 1/sqrt 2, w_n = 2 pi 20 Hz); at fs = 500 f_c the
    # bilinear design is indistinguishable from it
    wn, zeta = 2 * np.pi * 20.0, 1.0 / math.sqrt(2.0)
    wd = wn * math.sqrt(1.0 - zeta**2)

    def analog(tau):
        return 1.0 - math.exp(-zeta * wn * tau) * (math.cos(wd * tau)
                                                   + zeta / math.sqrt(1 - zeta**2)
                                                   * math.sin(wd * tau))

    t50 = optimize.brentq(lambda tau: analog(tau) - 0.5, 1e-6, 0.05)
    after = ~before
    i = np.argmax(out.values[after] >= 0.5)
    lag = out.t_s[after][i] - step_at
    assert lag == pytest.approx(t50, abs=2.0 / fs)
    assert 0.005 < lag < 0.02                  # the 20 Hz filter delays a step by ~10 ms
    overshoot = out.values.max() - 1.0
    assert overshoot == pytest.approx(math.exp(-math.pi), abs=0.002)   # 4.3 %
    assert out.values[-1] == pytest.approx(1.0, abs=1e-4)


def test_lowpass_rejects_nonuniform_input_and_cutoff_above_nyquist():
    t = np.array([0.0, 0.001, 0.0025, 0.003])
    with pytest.raises(ScenarioError, match="uniform"):
        measure(t, np.zeros(4), SensorSpec(lowpass_hz=20.0), rng())
    t = uniform(1.0, 30.0)
    with pytest.raises(ScenarioError, match="Nyquist"):
        measure(t, np.zeros(t.shape), SensorSpec(lowpass_hz=20.0), rng())


# --------------------------------------------------------------------------------- stuck
def test_stuck_sensor_repeats_its_last_reading():
    t = uniform(4.0, 1000.0)
    x = 1e5 * t
    out = measure(t, x, SensorSpec(noise_std=10.0, stuck_from_s=2.0025), rng(3))
    live, frozen = out.t_s < 2.0025, out.t_s >= 2.0025
    assert np.all(np.abs(out.values[live] - x[: live.sum()]) < 100.0)      # tracks (10 sigma)
    reading_then = out.values[live][-1]                                    # at t = 2.002 s
    np.testing.assert_array_equal(out.values[frozen], reading_then)


def test_stuck_sensor_at_a_given_value():
    t = uniform(2.0, 1000.0)
    out = measure(t, t, SensorSpec(stuck_from_s=1.0, stuck_value=-1.0), rng())
    np.testing.assert_array_equal(out.values[out.t_s >= 1.0], -1.0)
    np.testing.assert_array_equal(out.values[out.t_s < 1.0], t[t < 1.0])


# --------------------------------------------------------------------- missing samples
def test_dropout_fraction_matches_the_probability():
    p = 0.2
    t = uniform(100.0, 1000.0)
    x = np.sin(t)
    out = measure(t, x, SensorSpec(dropout_prob=p), rng(4))
    n = out.n_scheduled
    assert n == len(t)
    sigma = math.sqrt(p * (1 - p) / n)
    assert abs(out.n_missing / n - p) < 4.0 * sigma
    # the samples that arrive are untouched and on the schedule
    np.testing.assert_array_equal(out.t_s, t[out.delivered])
    np.testing.assert_array_equal(out.values, x[out.delivered])
    assert measure(t, x, SensorSpec(dropout_prob=1.0), rng()).n_delivered == 0


def test_gap_removes_exactly_its_window():
    t = uniform(3.0, 1000.0)
    out = measure(t, t, SensorSpec(gap_s=(1.0, 1.5)), rng())
    assert out.n_missing == 500                       # 1.000 ... 1.499 s, end excluded
    in_gap = (out.t_s >= 1.0 - 1e-9) & (out.t_s < 1.5 - 1e-9)
    assert not np.any(in_gap)
    assert np.any(np.isclose(out.t_s, 0.999)) and np.any(np.isclose(out.t_s, 1.5))


# --------------------------------------------------------------------------- determinism
def test_same_seed_same_output_and_different_seed_different():
    t = uniform(2.0, 1000.0)
    x = 5e5 + 2e5 * np.sin(2 * np.pi * 2 * t)
    spec = SensorSpec(rate_hz=500.0, noise_std=700.0, quantum=4000.0, lowpass_hz=20.0,
                      bias=1000.0, dropout_prob=0.05, gap_s=(0.5, 0.6), stuck_from_s=1.8)
    a = measure(t, x, spec, rng(11))
    b = measure(t, x, spec, rng(11))
    c = measure(t, x, spec, rng(12))
    np.testing.assert_array_equal(a.t_s, b.t_s)
    np.testing.assert_array_equal(a.values, b.values)
    assert not (a.t_s.shape == c.t_s.shape and np.array_equal(a.values, c.values))


# ---------------------------------------------------------------------------- validation
@pytest.mark.parametrize("kwargs", [
    {"rate_hz": 0.0}, {"rate_hz": -10.0}, {"noise_std": -1.0}, {"quantum": -0.1},
    {"lowpass_hz": 0.0}, {"dropout_prob": -0.1}, {"dropout_prob": 1.5},
    {"gap_s": (2.0, 1.0)}, {"gap_s": (1.0, 1.0)}, {"stuck_value": 3.0},
    {"noise_std": float("nan")},
])
def test_bad_sensor_specs_are_rejected(kwargs):
    with pytest.raises(ScenarioError):
        SensorSpec(**kwargs)


@pytest.mark.parametrize("t, x", [
    (np.array([]), np.array([])),
    (np.array([0.0, 1.0]), np.array([1.0])),
    (np.array([0.0, 1.0, 1.0]), np.zeros(3)),
    (np.array([0.0, 1.0]), np.array([0.0, np.nan])),
])
def test_bad_signals_are_rejected(t, x):
    with pytest.raises(ScenarioError):
        measure(t, x, SensorSpec(), rng())


def test_rng_must_be_a_generator():
    with pytest.raises(ScenarioError):
        measure(np.array([0.0, 1.0]), np.zeros(2), SensorSpec(), 42)
