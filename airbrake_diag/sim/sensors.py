"""A sensor and data-acquisition model applied to a simulated signal.

:func:`measure` turns a true signal (a model output sampled at times ``t_s``) into what a
transducer and DAQ would deliver, applying in this order:

1. low-pass filter on the true signal at its own rate (the thesis DAQ filtered at 20 Hz,
   chapter V; here a causal 2nd-order Butterworth, :func:`lowpass_sos`);
2. resampling at ``rate_hz``: sample times t_0 + k / rate_hz up to t_end, zero-order hold of
   the (filtered) series, i.e. each sample is the latest input value at or before its time;
3. bias; 4. white Gaussian noise; 5. quantization to a multiple of ``quantum``;
6. stuck: from ``stuck_from_s`` on the output repeats the reading it had then (or
   ``stuck_value``);
7. missing samples: independent dropouts with probability ``dropout_prob``, and every sample
   in the window ``gap_s = (start, end)``, start inclusive, end exclusive (a stale sensor).

Pure: the only randomness comes from the ``numpy.random.Generator`` passed in, so a given seed
gives identical output. Values are in the signal's units (e.g. Pa for a pressure); times [s].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from airbrake_diag.errors import ScenarioError

#: Order of the Butterworth low-pass of :func:`lowpass_sos`.
LOWPASS_ORDER = 2
#: Relative spread of the input sampling interval tolerated by the low-pass filter.
UNIFORM_SAMPLING_RTOL = 1e-3


def _finite(name: str, value: object) -> float:
    if (isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer)
            or not math.isfinite(float(value))):
        raise ScenarioError(f"sensor {name} must be a finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class SensorSpec:
    """What a sensor and its DAQ do to a signal; the defaults are an ideal 1 kHz sampler.

    Attributes
    ----------
    rate_hz : float
        Output sample rate [Hz], > 0.
    noise_std : float
        Standard deviation of additive white Gaussian noise [signal units], >= 0.
    quantum : float
        Quantization step [signal units], >= 0; 0 means none.
    lowpass_hz : float or None
        Cut-off [Hz] of the causal 2nd-order Butterworth low-pass applied to the true signal at
        its own rate (the thesis DAQ's 20 Hz digital filter); None for no filter.
    bias : float
        Constant offset added to every reading [signal units].
    stuck_from_s : float or None
        From this time [s] on the output stays at the reading it had at that time (the latest
        sample at or before it), or at ``stuck_value``.
    stuck_value : float or None
        The value a stuck sensor reads; needs ``stuck_from_s``.
    dropout_prob : float
        Probability in [0, 1] that a sample is missing, independently per sample.
    gap_s : tuple of float or None
        ``(start, end)`` [s]: every sample with start <= t < end is missing.

    Raises
    ------
    ScenarioError
        On a rate <= 0, a negative noise or quantum, a cut-off <= 0, a probability outside
        [0, 1], a gap with end <= start, ``stuck_value`` without ``stuck_from_s`` or a
        non-finite number.
    """

    rate_hz: float = 1000.0
    noise_std: float = 0.0
    quantum: float = 0.0
    lowpass_hz: float | None = None
    bias: float = 0.0
    stuck_from_s: float | None = None
    stuck_value: float | None = None
    dropout_prob: float = 0.0
    gap_s: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if not _finite("rate_hz", self.rate_hz) > 0.0:
            raise ScenarioError(f"sensor rate_hz must be > 0 Hz, got {self.rate_hz}")
        if _finite("noise_std", self.noise_std) < 0.0:
            raise ScenarioError(f"sensor noise_std must be >= 0, got {self.noise_std}")
        if _finite("quantum", self.quantum) < 0.0:
            raise ScenarioError(f"sensor quantum must be >= 0, got {self.quantum}")
        if self.lowpass_hz is not None and not _finite("lowpass_hz", self.lowpass_hz) > 0.0:
            raise ScenarioError(f"sensor lowpass_hz must be > 0 Hz, got {self.lowpass_hz}")
        _finite("bias", self.bias)
        if self.stuck_from_s is not None:
            _finite("stuck_from_s", self.stuck_from_s)
        if self.stuck_value is not None:
            _finite("stuck_value", self.stuck_value)
            if self.stuck_from_s is None:
                raise ScenarioError("sensor stuck_value needs stuck_from_s (when it sticks)")
        if not 0.0 <= _finite("dropout_prob", self.dropout_prob) <= 1.0:
            raise ScenarioError(f"sensor dropout_prob must be in [0, 1], got "
                                f"{self.dropout_prob}")
        if self.gap_s is not None:
            if len(self.gap_s) != 2:
                raise ScenarioError(f"sensor gap_s must be (start, end), got {self.gap_s!r}")
            start = _finite("gap start", self.gap_s[0])
            end = _finite("gap end", self.gap_s[1])
            if not end > start:
                raise ScenarioError(f"sensor gap_s must have end > start, got {self.gap_s!r}")


@dataclass(frozen=True, eq=False)
class SensorSamples:
    """The samples a sensor delivered.

    Attributes
    ----------
    t_s : numpy.ndarray
        Times [s] of the delivered samples (missing ones removed), increasing.
    values : numpy.ndarray
        Readings [signal units] at ``t_s``.
    delivered : numpy.ndarray
        Boolean mask over the full sampling schedule t_0 + k / rate_hz: True where the sample
        was delivered. ``t_s`` and ``values`` are the True entries.
    """

    t_s: np.ndarray
    values: np.ndarray
    delivered: np.ndarray = field(repr=False)

    @property
    def n_scheduled(self) -> int:
        """Number of samples the schedule had (delivered and missing)."""
        return int(self.delivered.shape[0])

    @property
    def n_delivered(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def n_missing(self) -> int:
        """Samples lost to dropouts and gaps."""
        return self.n_scheduled - self.n_delivered


def lowpass_sos(cutoff_hz: float, fs_hz: float) -> np.ndarray:
    """The DAQ low-pass: a 2nd-order digital Butterworth, second-order sections.

    Designed by ``scipy.signal.butter`` (bilinear transform with the cut-off pre-warped), so
    its gain is |H(f)| = 1 / sqrt(1 + (tan(pi f / fs) / tan(pi f_c / fs))^4), exactly 1 at DC
    and 1/sqrt(2) at the cut-off.

    Parameters
    ----------
    cutoff_hz : float
        Cut-off (-3 dB) frequency f_c [Hz], 0 < f_c < fs / 2.
    fs_hz : float
        Sample rate fs [Hz] of the signal it filters.

    Raises
    ------
    ScenarioError
        When the cut-off is not below the Nyquist frequency.
    """
    if not 0.0 < cutoff_hz < 0.5 * fs_hz:
        raise ScenarioError(f"low-pass cut-off {cutoff_hz} Hz must be in (0, {0.5 * fs_hz:g}) "
                            f"Hz, the Nyquist frequency of a {fs_hz:g} Hz signal")
    return signal.butter(LOWPASS_ORDER, cutoff_hz, btype="low", fs=fs_hz, output="sos")


def _lowpass(t_s: np.ndarray, values: np.ndarray, cutoff_hz: float) -> np.ndarray:
    """Causal low-pass of a uniformly sampled series, started at rest at its first value."""
    if len(t_s) < 2:
        return values.copy()
    dt = np.diff(t_s)
    mean_dt = (t_s[-1] - t_s[0]) / (len(t_s) - 1)
    if np.max(np.abs(dt - mean_dt)) > UNIFORM_SAMPLING_RTOL * mean_dt:
        raise ScenarioError("the sensor low-pass needs a uniformly sampled input series; the "
                            f"sampling interval varies from {dt.min():.6g} to {dt.max():.6g} s")
    sos = lowpass_sos(cutoff_hz, 1.0 / mean_dt)
    # Initial state: the filter has seen the first value forever (no start-up transient).
    zi = signal.sosfilt_zi(sos) * values[0]
    filtered, _ = signal.sosfilt(sos, values, zi=zi)
    return filtered


def measure(t_s: np.ndarray, values: np.ndarray, spec: SensorSpec,
            rng: np.random.Generator) -> SensorSamples:
    """What the sensor delivers when the true signal is ``values`` at times ``t_s``.

    Parameters
    ----------
    t_s : array_like
        Times [s] of the true signal, strictly increasing (uniform when ``spec.lowpass_hz``
        is set).
    values : array_like
        True signal [any unit], same length as ``t_s``, finite.
    spec : SensorSpec
        The sensor.
    rng : numpy.random.Generator
        Source of noise and dropouts; drawn from only for the effects that are on (noise
        first, then dropouts, one draw per scheduled sample each).

    Returns
    -------
    SensorSamples
        The delivered samples on the schedule t_s[0] + k / rate_hz, k = 0, 1, ... while
        <= t_s[-1]. The order of effects is in the module docstring.

    Raises
    ------
    ScenarioError
        On mismatched, empty, non-finite or non-increasing inputs, a generator of the wrong
        type, or a low-pass cut-off at or above the input's Nyquist frequency.
    """
    if not isinstance(rng, np.random.Generator):
        raise ScenarioError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    t = np.asarray(t_s, dtype=np.float64)
    x = np.asarray(values, dtype=np.float64)
    if t.ndim != 1 or x.ndim != 1 or t.shape != x.shape:
        raise ScenarioError(f"sensor input: t_s and values must be 1-D of the same length, got "
                            f"shapes {t.shape} and {x.shape}")
    if t.size == 0:
        raise ScenarioError("sensor input is empty")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(x))):
        raise ScenarioError("sensor input contains non-finite times or values")
    if t.size > 1 and not np.all(np.diff(t) > 0.0):
        raise ScenarioError("sensor input times must be strictly increasing")

    # 1. low-pass on the true signal, at its own rate
    if spec.lowpass_hz is not None:
        x = _lowpass(t, x, float(spec.lowpass_hz))

    # 2. schedule and zero-order hold; tol absorbs rounding of k / rate against the input grid
    rate = float(spec.rate_hz)
    period = 1.0 / rate
    min_dt = float(np.min(np.diff(t))) if t.size > 1 else period
    tol = 1e-6 * min(min_dt, period)
    n_out = int(math.floor((t[-1] - t[0]) * rate + 1e-6)) + 1
    t_out = t[0] + np.arange(n_out, dtype=np.float64) / rate
    idx = np.clip(np.searchsorted(t, t_out + tol, side="right") - 1, 0, t.size - 1)
    y = x[idx]

    # 3.-5. bias, noise, quantization
    y = y + float(spec.bias)
    if spec.noise_std > 0.0:
        y = y + rng.normal(0.0, float(spec.noise_std), n_out)
    if spec.quantum > 0.0:
        y = float(spec.quantum) * np.round(y / float(spec.quantum))

    # 6. stuck
    if spec.stuck_from_s is not None:
        frozen = t_out >= float(spec.stuck_from_s) - tol
        if np.any(frozen):
            if spec.stuck_value is not None:
                y[frozen] = float(spec.stuck_value)
            else:
                ref = max(int(np.searchsorted(t_out, float(spec.stuck_from_s) + tol,
                                              side="right")) - 1, 0)
                y[frozen] = y[ref]

    # 7. missing samples
    delivered = np.ones(n_out, dtype=bool)
    if spec.dropout_prob > 0.0:
        delivered &= rng.random(n_out) >= float(spec.dropout_prob)
    if spec.gap_s is not None:
        start, end = float(spec.gap_s[0]), float(spec.gap_s[1])
        delivered &= ~((t_out >= start - tol) & (t_out < end - tol))

    return SensorSamples(t_s=t_out[delivered], values=y[delivered], delivered=delivered)


__all__ = ["LOWPASS_ORDER", "SensorSamples", "SensorSpec", "lowpass_sos", "measure"]
