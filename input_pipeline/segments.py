"""Label segments = the visual-odometry intervals of the telemetry, and their proprioceptive spectra.

A slip measurement is made per visual-odometry (VO) interval: the rover stops, images, and the
VO pose change since the previous stop is compared with the wheel odometry over the same drive
(S = |dp_wo - dp_vo| / dist_wo). So each label segment is one such interval and carries exactly one
measurement; cutting the drive at other places (e.g. every metre of estimated distance) would mix
two measurements in one segment.

What the telemetry must carry (docs/dataset.md, docs/labels.md):
- `segment_start_time`, `segment_end_time` (K each, s, on the telemetry clock): interval k runs
  over [start_k, end_k); in the synthetic format these are the capture times of frames k and
  k+1, on real data the VO update times. Missing fields raise a ValueError naming the file and
  the field: there is no fallback to distance cuts.
- `slip` (T): the slip channel; its value over interval k is that interval's slip. In the format
  it is constant over an interval (`slip[t] = segment_slip[segment_index[t]]`); the mean over the
  interval's samples is taken, so a channel that varies inside an interval gives its average.
  `segment_slip` itself is not read, which keeps the rule the same for data that lacks it.

Telemetry samples outside every interval (before the first start, after the last end) belong to
no segment (id -1): they are not driven between two VO updates.

Each segment gets
- `slip`: the slip channel over its samples (above), clipped to [0, 1]; NaN for an interval with
  no telemetry sample;
- `psd`: Welch power spectral densities (`scipy.signal.welch`, Hann window, mean removed) of
  nine channels, in the order of `CHANNELS`: tilt, slip, the 4 rocker-bogie angles and the
  3 accelerations. Intervals differ in length (~1 m of drive at 3-4 cm/s plus the imaging stops:
  ~200-270 samples at 8 Hz), so the transform length is fixed instead of the input:
  nfft = `NFFT` (64) always, nperseg = min(64, n) for a segment of n samples. A long segment is
  averaged over 50%-overlapping 64-sample windows (no truncation); a short one is one
  zero-padded window. Every segment therefore yields `N_FREQ` = NFFT/2 + 1 = 33 bins from 0 to
  fs/2 (4 Hz). Values are log10(PSD + `LOG_EPS`), channel-major, flattened to
  F = 9 x 33 = 297 (`F`). A segment with fewer than `MIN_SAMPLES` samples has no spectrum:
  its row is log10(LOG_EPS) everywhere.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import signal

CHANNELS = ("tilt", "slip", "rocker_bogie_0", "rocker_bogie_1", "rocker_bogie_2", "rocker_bogie_3",
            "accel_x", "accel_y", "accel_z")
NFFT = 64
N_FREQ = NFFT // 2 + 1
F = len(CHANNELS) * N_FREQ
LOG_EPS = 1e-12
MIN_SAMPLES = 4
INTERVAL_FIELDS = ("segment_start_time", "segment_end_time")


@dataclasses.dataclass(frozen=True)
class Segments:
    """The VO intervals of one sol's drive (S segments over T telemetry samples)."""

    seg_T: np.ndarray        # int32 segment of each telemetry sample, -1 outside every interval
    dist_T: np.ndarray       # float64 cumulative distance travelled by the rover origin (m)
    slip_S: np.ndarray       # float32 slip per segment, in [0, 1] (NaN: no sample)
    psd_SxF: np.ndarray      # float32 log10 PSDs, channel-major
    count_S: np.ndarray      # int32 telemetry samples per segment
    start_S: np.ndarray      # float64 interval start times (s)
    end_S: np.ndarray        # float64 interval end times (s)

    @property
    def num(self) -> int:
        return int(self.slip_S.shape[0])

    def at_time(self, t_N) -> np.ndarray:
        """Segment of each time (int64; -1 outside every interval)."""
        return interval_of(self.start_S, self.end_S, t_N)


def interval_of(start_S, end_S, t_N) -> np.ndarray:
    """Index k of the interval [start_k, end_k) holding each time, -1 for none (intervals sorted)."""
    t = np.asarray(t_N, np.float64)
    k = np.searchsorted(start_S, t, side="right") - 1
    inside = (k >= 0) & (t < end_S[np.clip(k, 0, len(end_S) - 1)]) if len(end_S) else np.zeros(t.shape, bool)
    return np.where(inside, k, -1).astype(np.int64)


def cumulative_distance(position_Tx3: np.ndarray) -> np.ndarray:
    step_T = np.linalg.norm(np.diff(position_Tx3, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(step_T)])


def sample_rate(time_T: np.ndarray, *, name: str = "telemetry") -> float:
    """Telemetry rate from the median sample spacing (robust to a few dropped samples)."""
    dt_T = np.diff(np.asarray(time_T, np.float64))
    if dt_T.size == 0 or not np.all(np.isfinite(dt_T)) or np.any(dt_T <= 0):
        raise ValueError(f"{name}: field 'time' must be finite and strictly increasing")
    return float(1.0 / np.median(dt_T))


def channels_TxC(telemetry: dict, *, name: str = "telemetry") -> np.ndarray:
    """Stack the nine PSD channels of `CHANNELS` (checking each field's shape)."""
    T = len(telemetry["time"])
    want = {"tilt": (T,), "slip": (T,), "rocker_bogie": (T, 4), "accel": (T, 3)}
    for key, shape in want.items():
        if key not in telemetry:
            raise ValueError(f"{name}: missing field {key!r}")
        if np.shape(telemetry[key]) != shape:
            raise ValueError(f"{name}: field {key!r} has shape {np.shape(telemetry[key])}, expected {shape}")
    cols = [telemetry["tilt"][:, None], telemetry["slip"][:, None], telemetry["rocker_bogie"], telemetry["accel"]]
    x_TxC = np.concatenate([np.asarray(c, np.float64) for c in cols], axis=1)
    if not np.all(np.isfinite(x_TxC)):
        raise ValueError(f"{name}: non-finite values in tilt/slip/rocker_bogie/accel")
    return x_TxC


def segment_psd(x_NxC: np.ndarray, *, fs: float) -> np.ndarray:
    """log10 Welch PSDs of one segment's samples -> (C * N_FREQ,), channel-major."""
    n, c = x_NxC.shape
    if n < MIN_SAMPLES:
        return np.full(c * N_FREQ, np.log10(LOG_EPS), np.float32)
    _, p_CxF = signal.welch(x_NxC, fs=fs, window="hann", nperseg=min(NFFT, n), nfft=NFFT,
                            detrend="constant", axis=0)
    # welch returns F x C when axis=0; transpose to channel-major.
    return np.log10(p_CxF.T + LOG_EPS).astype(np.float32).reshape(-1)


def intervals(telemetry: dict, *, name: str = "telemetry") -> tuple[np.ndarray, np.ndarray]:
    """(start_K, end_K) of the VO intervals, checked: finite, start < end, in time order, no overlap."""
    for key in INTERVAL_FIELDS:
        if key not in telemetry:
            raise ValueError(f"{name}: field {key!r} is missing; label segments are the visual-odometry "
                             "intervals (segment_start_time, segment_end_time), see docs/labels.md")
    start = np.asarray(telemetry["segment_start_time"], np.float64)
    end = np.asarray(telemetry["segment_end_time"], np.float64)
    if start.ndim != 1 or start.shape != end.shape or start.size == 0:
        raise ValueError(f"{name}: fields 'segment_start_time' {start.shape} and 'segment_end_time' {end.shape} "
                         "must be two equal, non-empty 1-D arrays")
    if not (np.all(np.isfinite(start)) and np.all(np.isfinite(end))):
        raise ValueError(f"{name}: field 'segment_start_time' or 'segment_end_time' is not finite")
    if np.any(end <= start):
        k = int(np.flatnonzero(end <= start)[0])
        raise ValueError(f"{name}: field 'segment_end_time'[{k}] = {end[k]} is not after its start {start[k]}")
    if np.any(start[1:] < end[:-1] - 1e-9):
        k = int(np.flatnonzero(start[1:] < end[:-1] - 1e-9)[0]) + 1
        raise ValueError(f"{name}: field 'segment_start_time'[{k}] = {start[k]} starts before interval {k - 1} "
                         f"ends ({end[k - 1]}); intervals must be in time order without overlap")
    return start, end


def build_segments(telemetry: dict, *, name: str = "telemetry") -> Segments:
    """The sol's VO intervals with slip and PSDs (module docstring). `name` (the telemetry file)
    goes into error messages."""
    pos_Tx3 = np.asarray(telemetry["position"], np.float64)
    T = len(telemetry["time"])
    if pos_Tx3.shape != (T, 3):
        raise ValueError(f"{name}: field 'position' has shape {pos_Tx3.shape}, expected {(T, 3)}")
    if T < 2:
        raise ValueError(f"{name}: {T} telemetry samples, need at least 2")
    fs = sample_rate(telemetry["time"], name=name)
    x_TxC = channels_TxC(telemetry, name=name)
    start, end = intervals(telemetry, name=name)
    seg_T = interval_of(start, end, telemetry["time"]).astype(np.int32)
    S = len(start)
    psd_SxF = np.empty((S, F), np.float32)
    slip_S = np.full(S, np.nan, np.float32)
    count_S = np.bincount(seg_T[seg_T >= 0], minlength=S).astype(np.int32)
    # Samples are in time order, so each interval is a contiguous run of samples.
    lo_S = np.searchsorted(np.asarray(telemetry["time"], np.float64), start, side="left")
    for s in range(S):
        lo, hi = lo_S[s], lo_S[s] + count_S[s]
        psd_SxF[s] = segment_psd(x_TxC[lo:hi], fs=fs)
        if hi > lo:
            slip_S[s] = float(np.clip(np.mean(x_TxC[lo:hi, 1]), 0.0, 1.0))
    return Segments(seg_T=seg_T, dist_T=cumulative_distance(pos_Tx3), slip_S=slip_S, psd_SxF=psd_SxF,
                    count_S=count_S, start_S=start, end_S=end)
