"""Kinect-like sensor noise for synthetic skeletons (30 Hz NiTE-style tracking).

The model, applied in this order to clean joint positions (T, 15, 3):

1. **Limb swaps.** Episodes start as a Poisson process of ``swap_per_min`` per minute; each lasts
   ``swap_frames`` frames (uniform, inclusive) and exchanges the left and right positions of one
   limb's distal joints, arm (elbow, hand) or leg (knee, foot) with equal probability -- the
   classic skeleton-tracker confusion when limbs cross or the body turns.
2. **Jitter.** Every joint and axis gets independent first-order autoregressive noise with
   correlation time ``jitter_tau_s`` (tracker jitter is not white at 30 Hz: it wanders over a
   few frames). Its stationary per-axis std is ``jitter_m`` for the trunk and head, times
   ``extremity_gain`` for hands and feet (small, fast, often self-occluded), times
   ``depth_axis_gain`` on z (structured-light depth is the noisiest axis), and scales with the
   joint's depth as ``(z / ref_depth_m) ** 2`` (depth error of triangulating sensors grows with
   the square of the distance).
3. **Joint dropouts.** Per joint, dropout episodes of ``dropout_frames`` frames (uniform,
   inclusive) start at a rate chosen so that the expected fraction of dropped joint-frames is
   ``dropout_fraction`` on average over joints, hands and feet ``extremity_dropout_gain`` times as
   often as the others. A dropped joint has conf 0 and NaN position.
4. **Tracking losses.** Episodes start at ``loss_per_min`` per minute and last ``loss_s`` seconds
   (uniform); every joint has conf 0 and NaN position.

Episodes of one kind never overlap (a new one can start only after the last ended). Tracked
joints have conf 1. Everything is drawn from the generator passed in, so a seed fixes the noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.signal import lfilter

from puppetry.human import INDEX, NUM_JOINTS
from puppetry.rig.model import FloatArray

EXTREMITIES: tuple[str, ...] = ("left_hand", "right_hand", "left_foot", "right_foot")
#: Joints exchanged by a swap of each limb (their left/right mirrors swap places).
SWAP_LIMBS: dict[str, tuple[str, ...]] = {"arm": ("elbow", "hand"), "leg": ("knee", "foot")}


@dataclass(frozen=True)
class NoiseConfig:
    """Rates and magnitudes of the sensor noise model (see the module docstring).

    The defaults are the "full" Kinect-like setting used for naive-user takes.
    """

    jitter_m: float = 0.012
    extremity_gain: float = 1.6
    depth_axis_gain: float = 1.3
    ref_depth_m: float = 2.5
    jitter_tau_s: float = 0.1
    dropout_fraction: float = 0.01
    dropout_frames: tuple[int, int] = (2, 8)
    extremity_dropout_gain: float = 2.0
    loss_per_min: float = 0.5
    loss_s: tuple[float, float] = (0.2, 1.0)
    swap_per_min: float = 1.0
    swap_frames: tuple[int, int] = (3, 10)

    @classmethod
    def full(cls) -> NoiseConfig:
        """Kinect-like noise of a consumer sensor in a living room (the defaults)."""
        return cls()

    @classmethod
    def light(cls) -> NoiseConfig:
        """The designer's studio take: jitter only (no dropouts, losses or swaps).

        The paper's designer re-records a take he does not like, so his takes are clean of gross
        tracking errors; only the sensor's jitter remains.
        """
        return cls(jitter_m=0.008, dropout_fraction=0.0, loss_per_min=0.0, swap_per_min=0.0)

    @classmethod
    def none(cls) -> NoiseConfig:
        """No noise at all (ground truth)."""
        return cls(jitter_m=0.0, dropout_fraction=0.0, loss_per_min=0.0, swap_per_min=0.0)

    def joint_jitter_gain(self) -> FloatArray:
        """(15,) per-joint jitter multiplier (extremities noisier)."""
        g = np.ones(NUM_JOINTS)
        for j in EXTREMITIES:
            g[INDEX[j]] = self.extremity_gain
        return g

    def joint_dropout_fraction(self) -> FloatArray:
        """(15,) expected dropped fraction per joint; its mean is ``dropout_fraction``."""
        w = np.ones(NUM_JOINTS)
        for j in EXTREMITIES:
            w[INDEX[j]] = self.extremity_dropout_gain
        return np.clip(self.dropout_fraction * w / w.mean(), 0.0, 0.5)


@dataclass
class NoiseLog:
    """What the noise model did, for tests and diagnostics (frame ranges are [start, stop))."""

    swaps: list[tuple[str, int, int]] = field(default_factory=list)
    dropouts: list[tuple[int, int, int]] = field(default_factory=list)  # (joint, start, stop)
    losses: list[tuple[int, int]] = field(default_factory=list)


def _episodes(
    n: int, start_prob: float, length: tuple[int, int], rng: np.random.Generator
) -> list[tuple[int, int]]:
    """Non-overlapping [start, stop) episodes: Bernoulli starts per free frame, uniform lengths."""
    out: list[tuple[int, int]] = []
    if start_prob <= 0.0 or n == 0:
        return out
    starts = rng.random(n) < start_prob
    lengths = rng.integers(length[0], length[1] + 1, size=n)
    t = 0
    while t < n:
        if starts[t]:
            stop = min(n, t + int(lengths[t]))
            out.append((t, stop))
            t = stop
        else:
            t += 1
    return out


def ar1(shape: tuple[int, ...], rho: float, rng: np.random.Generator) -> FloatArray:
    """Unit-variance stationary AR(1) noise along axis 0 with lag-one correlation ``rho``."""
    e = rng.standard_normal(shape)
    if rho <= 0.0:
        return e
    # Scaling the innovations by sqrt(1 - rho^2) and starting from the stationary law keeps the
    # variance at 1 from the first frame on.
    e[1:] *= np.sqrt(1.0 - rho * rho)
    return lfilter([1.0], [1.0, -rho], e, axis=0)


def apply_noise(
    positions: FloatArray, fps: float, config: NoiseConfig, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray, NoiseLog]:
    """Noisy positions (T, 15, 3, NaN where missing), conf (T, 15) and the log of events."""
    pos = np.array(positions, dtype=np.float64, copy=True)
    n = pos.shape[0]
    log = NoiseLog()
    conf = np.ones((n, NUM_JOINTS))

    # 1. swaps (on clean positions: the tracker mislabels limbs, then its jitter applies)
    mean_swap = 0.5 * (config.swap_frames[0] + config.swap_frames[1])
    for a, b in _episodes(n, _start_prob(config.swap_per_min / (60.0 * fps), mean_swap),
                          config.swap_frames, rng):
        limb = "arm" if rng.random() < 0.5 else "leg"
        for part in SWAP_LIMBS[limb]:
            li, ri = INDEX[f"left_{part}"], INDEX[f"right_{part}"]
            pos[a:b, [li, ri]] = pos[a:b, [ri, li]]
        log.swaps.append((limb, a, b))

    # 2. jitter
    if config.jitter_m > 0.0 and n:
        rho = float(np.exp(-1.0 / (fps * config.jitter_tau_s))) if config.jitter_tau_s > 0 else 0.0
        noise = ar1((n, NUM_JOINTS, 3), rho, rng)
        depth = np.clip(pos[..., 2], 0.3, None) / config.ref_depth_m
        std = config.jitter_m * config.joint_jitter_gain()[None, :] * depth**2  # (T, 15)
        axis_gain = np.array([1.0, 1.0, config.depth_axis_gain])
        pos += noise * std[..., None] * axis_gain

    # 3. dropouts per joint
    mean_drop = 0.5 * (config.dropout_frames[0] + config.dropout_frames[1])
    for j, frac in enumerate(config.joint_dropout_fraction()):
        if frac <= 0.0:
            continue
        # A fraction f of frames covered by episodes of mean length L, each followed by free
        # frames starting one with probability p: f = pL / (1 + pL) -> p = f / (L (1 - f)).
        p = frac / (mean_drop * (1.0 - frac))
        for a, b in _episodes(n, p, config.dropout_frames, rng):
            conf[a:b, j] = 0.0
            log.dropouts.append((j, a, b))

    # 4. tracking losses
    lo = max(1, round(float(config.loss_s[0] * fps)))
    hi = max(lo, round(float(config.loss_s[1] * fps)))
    for a, b in _episodes(n, _start_prob(config.loss_per_min / (60.0 * fps), 0.5 * (lo + hi)),
                          (lo, hi), rng):
        conf[a:b] = 0.0
        log.losses.append((a, b))

    pos[conf == 0.0] = np.nan
    return pos, conf, log


def _start_prob(rate_per_frame: float, mean_len: float) -> float:
    """Per-free-frame start probability giving ``rate_per_frame`` episodes per frame overall.

    Episodes can only start on frames not inside one, so the per-free-frame probability is
    slightly higher than the overall rate: r = p / (1 + p L) -> p = r / (1 - r L).
    """
    if rate_per_frame <= 0.0:
        return 0.0
    return rate_per_frame / max(1e-6, 1.0 - rate_per_frame * mean_len)
