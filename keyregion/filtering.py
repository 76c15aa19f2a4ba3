"""The constant-velocity Kalman filter of kr-locate, and its lock / coast / nofix state.

State [e, n, ve, vn] in metres and metres per second in a local east/north frame (filterpy).
Two findings of the VNS report shape it:
- the time step is the real elapsed time between calls, taken from the frame timestamps and
  never from a nominal frame rate: frames are dropped and processing is slower than the video,
  and a nominal dt makes the filter lag the true motion by hundreds of metres;
- it coasts honestly: without an accepted fix it predicts on its velocity for at most
  `coast_s` seconds, with a covariance that grows, and then says `nofix` instead of inventing
  a position.
Measurement noise follows the lock strength (the caller turns it into `Measurement.sigma_m`),
so confident fixes move the state more than weak ones. A chi-square gate keeps a wrong fix
from pulling the track away, and a re-acquisition rule keeps the gate from locking the filter
out for good when it is the track, not the fix, that is wrong.

Visual odometry (`odometry.py`) enters as a `Displacement`: the motion since the previous
step, a measurement of the difference of two positions. It is fused by stochastic cloning
(the previous position joins the state for the update), so it constrains where the camera
went, not where it is, and between fixes the track follows the ground instead of a constant
velocity, for up to `odometry_coast_s`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from filterpy.kalman import predict as kf_predict

from .errors import InputError
from .geo import LocalFrame
from .tracks import TrackPoint

_H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])


def _finite(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"{name} must be a finite number, got {value!r}")


def _positive(name: str, value: float, allow_zero: bool = False, allow_inf: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
        raise InputError(f"{name} must be a number, got {value!r}")
    if (value < 0 or (value == 0 and not allow_zero)) or (math.isinf(value) and not allow_inf):
        bound = ">= 0" if allow_zero else "> 0"
        raise InputError(f"{name} must be {bound}{'' if allow_inf else ' and finite'}, got {value!r}")


@dataclass(frozen=True)
class FilterConfig:
    """Every knob of the track filter, with the reason for its default.

    - `accel_sigma_mps2` (2.0): 1-sigma of the white acceleration the constant-velocity model
      does not explain. A survey multirotor at 10-15 m/s turns at 1-3 m/s^2; smaller values lag
      in turns (where the paper saw its largest deviation), larger ones pass more fix noise.
    - `init_velocity_sigma_mps` (10.0): the velocity is unknown at the first fix and starts at
      zero; 10 m/s covers survey speeds so the first few fixes set it quickly.
    - `coast_s` (3.0): seconds without an accepted fix after which the status is `nofix`. At
      ~1 fix/s (the paper's 1.17 FPS) this bridges two or three missed frames; beyond that a
      constant-velocity guess at survey speed drifts by more than the fix error.
    - `gate_chi2` (13.82): chi-square bound on the squared 2-D Mahalanobis distance of a fix to
      the prediction, 99.9 % for two degrees of freedom, so a consistent fix is rejected once in
      a thousand. `math.inf` turns the gate off.
    - `min_gate_m` (10.0): a fix this close (metres) to the prediction is always accepted, so a
      filter made over-confident by many fixes cannot reject fixes that are only a car length
      off. It must stay well under the distance of a wrong match (a neighbouring car row).
    - `reacquire_s` (3.0): when every fix for this long has been rejected, the filter, not the
      fixes, is taken to be wrong (locked onto a bad fix, or lost the vehicle) and it
      re-initialises on the next rejected fix. Equal to `coast_s`: once the track would have
      lapsed to `nofix` anyway, persistent fixes deserve trust.
    - `reacquire_fixes` (3): sooner than that, this many successive rejected fixes that agree
      with each other (each within the gate of a fresh track through the ones before it)
      restart the track on them. A video at 10 frames/s that drops frames in a turn leaves the
      constant-velocity prediction wrong, not the fixes, and 3 s would be 30 frames lost;
      scattered wrong locks do not agree with each other, and a new track needs two fixes to
      know its velocity, so the third is the first that can be checked. 0 turns it off.
    - `odometry_coast_s` (30.0): how long odometry (`Displacement`) alone may carry the track
      after the last fix, as long as it keeps coming (a gap longer than `coast_s` ends it). Its
      error grows with the distance flown (about 1 % of it, plus the heading's share), so 30 s at
      survey speed stays within a few metres; the sigma says how many.
    - `odometry_gate_chi2` (13.82): the same 99.9 % bound for a displacement against the
      predicted motion; a frame pair matched on something that moves (a car, a shadow) fails it.
      A displacement within `min_gate_m` of the predicted one always passes, as a fix does: at a
      sharp corner (the benchmark flights turn 50-100° between frames) it is the constant-
      velocity prediction that is wrong, and odometry has already checked its turn against the
      compass.
    """

    accel_sigma_mps2: float = 2.0
    init_velocity_sigma_mps: float = 10.0
    coast_s: float = 3.0
    gate_chi2: float = 13.82
    min_gate_m: float = 10.0
    reacquire_s: float = 3.0
    reacquire_fixes: int = 3
    odometry_coast_s: float = 30.0
    odometry_gate_chi2: float = 13.82

    def __post_init__(self) -> None:
        _positive("accel_sigma_mps2", self.accel_sigma_mps2)
        _positive("init_velocity_sigma_mps", self.init_velocity_sigma_mps)
        _positive("coast_s", self.coast_s, allow_zero=True)
        _positive("gate_chi2", self.gate_chi2, allow_inf=True)
        _positive("min_gate_m", self.min_gate_m, allow_zero=True)
        _positive("reacquire_s", self.reacquire_s, allow_zero=True)
        _positive("odometry_coast_s", self.odometry_coast_s, allow_zero=True)
        if isinstance(self.reacquire_fixes, bool) or not isinstance(self.reacquire_fixes, int) or \
                self.reacquire_fixes < 0 or self.reacquire_fixes == 1:
            raise InputError(f"reacquire_fixes must be 0 (off) or a whole number >= 2, got {self.reacquire_fixes!r}")
        _positive("odometry_gate_chi2", self.odometry_gate_chi2, allow_inf=True)


@dataclass(frozen=True)
class Measurement:
    """One camera position fix in the local frame.

    `sigma_m` is the 1-sigma error per horizontal axis (R = sigma_m^2 I); the caller derives it
    from the lock strength (inliers, residuals, match probabilities). A `trusted` fix (one so
    well supported that it is unlikely to be a wrong lock, e.g. many mutually consistent landmarks)
    is not gated out while the track coasts: outside the gate it is the prediction that is wrong
    (a sharp turn while coasting), and the track restarts on the fix. Right after a lock, the
    prediction from it is trusted over such a fix, which joins the rejected ones (re-acquisition):
    rows of parked cars alike a row apart can make ten cars agree (a 5 frames/s video once locked
    19 m off that way).
    """

    e: float
    n: float
    sigma_m: float
    heading_deg: float | None = None
    trusted: bool = False

    def __post_init__(self) -> None:
        _finite("measurement e", self.e)
        _finite("measurement n", self.n)
        _positive("measurement sigma_m", self.sigma_m)
        if self.heading_deg is not None:
            _finite("measurement heading_deg", self.heading_deg)


@dataclass(frozen=True)
class Displacement:
    """How far the camera moved (east, north metres) since the previous step, from visual
    odometry: a measurement of the difference of two positions, not of either."""

    de: float
    dn: float
    sigma_m: float

    def __post_init__(self) -> None:
        _finite("displacement de", self.de)
        _finite("displacement dn", self.dn)
        _positive("displacement sigma_m", self.sigma_m)


@dataclass(frozen=True)
class FilterState:
    """The filter's answer at one time.

    Position, velocity, sigma and heading are None with `nofix`: no honest estimate exists.
    `sigma_m` is sqrt of the mean of the e and n position variances, i.e. the 1-sigma per axis
    in the same sense as `Measurement.sigma_m`; `speed_sigma_mps` the same for the velocity (what an
    autopilot takes as GPS speed accuracy). `innovation_m` is the distance (metres) of this
    step's measurement to the prediction, whether accepted or not; None without a measurement
    or when the measurement started the track. `heading_deg` is the last accepted heading.
    `moved` says a displacement was fused in this step.
    """

    time_s: float
    status: str
    accepted: bool
    moved: bool = False
    e: float | None = None
    n: float | None = None
    ve: float | None = None
    vn: float | None = None
    sigma_m: float | None = None
    innovation_m: float | None = None
    heading_deg: float | None = None
    speed_sigma_mps: float | None = None

    def to_track_point(self, frame: int, local: LocalFrame, alt_m: float | None = None, matches: int = 0,
                       inliers: int = 0, sources: str = "", reason: str = "") -> TrackPoint:
        """The track record for `frame`, with the local position turned into WGS-84 by `local`."""
        if self.e is None or self.n is None:
            return TrackPoint(frame, self.time_s, self.status, matches=matches, inliers=inliers, sources=sources,
                              reason=reason)
        lat, lon = local.to_latlon(self.e, self.n)
        return TrackPoint(frame, self.time_s, self.status, lat=lat, lon=lon, alt_m=alt_m,
                          heading_deg=self.heading_deg, matches=matches, inliers=inliers,
                          sigma_m=self.sigma_m, ve_mps=self.ve, vn_mps=self.vn, speed_sigma_mps=self.speed_sigma_mps,
                          sources=sources, reason=reason)


class TrackFilter:
    """Constant-velocity Kalman filter stepped once per frame with that frame's timestamp, fed
    position fixes and, where odometry gives them, displacements."""

    def __init__(self, config: FilterConfig | None = None) -> None:
        self.config = config or FilterConfig()
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next fix starts a new track."""
        self._kf: KalmanFilter | None = None
        self._time: float | None = None
        self._last_lock: float | None = None
        self._last_support: float | None = None   # the last fix, or odometry carried on from it
        self._rejecting_since: float | None = None
        self._rejected: list[tuple[float, Measurement]] = []   # successive rejected fixes, the newest last
        self._heading: float | None = None
        self._cruise_mps = 0.0   # the speed at the last step without a turn

    def _check_time(self, time_s: float, strict: bool) -> float:
        _finite("time_s", time_s)
        if self._time is not None and (time_s < self._time or (strict and time_s == self._time)):
            raise InputError(f"time_s {time_s!r} does not increase (last step was at {self._time!r}); "
                             "frames must be given in time order with distinct timestamps")
        return float(time_s)

    def _motion(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        q = Q_discrete_white_noise(dim=2, dt=dt, var=self.config.accel_sigma_mps2**2, block_size=2,
                                   order_by_dim=False)
        return f, q

    def _turning(self, p: np.ndarray, turn_deg: float) -> np.ndarray:
        """The covariance with the velocity made as uncertain as a turn of `turn_deg` makes it: a
        constant-velocity prediction through a survey's 90° turn at 8 m/s lands ~11 m off, where
        the gate of a locked track is a few metres. Only the spread grows: a multicopter need not
        fly where it points, so the velocity itself is not turned. The speed is the larger of the
        estimate's and the cruise's before the turn began: a fix made half-way through a turn
        leaves the estimate short (a 97° turn at 9 m/s left 5 m/s, and the next 27° of it 11 m off)."""
        if not turn_deg:
            return p
        speed = max(float(np.hypot(*self._kf.x[2:])), self._cruise_mps)
        p = p.copy()
        p[2:, 2:] += np.eye(2) * (2.0 * speed * math.sin(math.radians(abs(turn_deg)) / 2.0)) ** 2
        return p

    def predict(self, time_s: float, turn_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray] | None:
        """Predicted mean (e, n) and its 2x2 covariance at `time_s`, leaving the filter unchanged;
        `turn_deg`: the compass's turn since the last step (`geo.compass_turn`).

        For the caller to gate candidate fixes; None before the first fix (nothing to gate on).
        """
        time_s = self._check_time(time_s, strict=False)
        if self._kf is None:
            return None
        x, p = self._kf.x, self._turning(self._kf.P, turn_deg)
        if time_s > self._time:
            f, q = self._motion(time_s - self._time)
            x, p = kf_predict(x, p, F=f, Q=q)
        return x[:2].copy(), p[:2, :2].copy()

    def accepts(self, time_s: float, measurement: Measurement) -> bool:
        """Whether `step(time_s, measurement)` would pass the gate (re-acquisition aside)."""
        prediction = self.predict(time_s)
        return prediction is None or self._gate(measurement, *prediction)[0]

    def _gate(self, m: Measurement, mean: np.ndarray, cov: np.ndarray, min_gate_m: float | None = None
              ) -> tuple[bool, float]:
        """(accepted, innovation distance in metres) of `m` against a prediction: within the
        chi-square gate, or within `min_gate_m` (default the config's) of it."""
        y = np.array([m.e, m.n]) - mean
        d2 = float(y @ np.linalg.solve(cov + np.eye(2) * m.sigma_m**2, y))
        dist = float(np.hypot(*y))
        near = self.config.min_gate_m if min_gate_m is None else min_gate_m
        return d2 <= self.config.gate_chi2 or dist <= near, dist

    def _update(self, m: Measurement) -> None:
        """Fuse an accepted fix (and its heading, where it has one)."""
        self._kf.update(np.array([m.e, m.n]), R=np.eye(2) * m.sigma_m**2)
        if m.heading_deg is not None:
            self._heading = m.heading_deg

    def _start(self, m: Measurement) -> None:
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.x = np.array([m.e, m.n, 0.0, 0.0])
        v2 = self.config.init_velocity_sigma_mps**2
        kf.P = np.diag([m.sigma_m**2, m.sigma_m**2, v2, v2])
        kf.H = _H.copy()
        self._kf = kf
        self._heading = m.heading_deg

    def _replay(self, fixes: list[tuple[float, Measurement]]) -> bool:
        """Start a track on `fixes` (time order) as if they had come alone; False, and the
        track as it was, when one of them fails the chi-square gate of the fresh track."""
        kept = self._kf, self._heading
        self._start(fixes[0][1])
        for (t0, _), (t1, m) in zip(fixes, fixes[1:]):
            f, q = self._motion(t1 - t0)
            self._kf.predict(F=f, Q=q)
            if not self._gate(m, self._kf.x[:2], self._kf.P[:2, :2], min_gate_m=0.0)[0]:
                self._kf, self._heading = kept
                return False
            self._update(m)
        return True

    def _reacquired(self, time_s: float, m: Measurement) -> bool:
        """Whether a rejected fix restarts the track (`reacquire_s`, `reacquire_fixes`); it is
        kept among the successive rejected ones either way."""
        n = self.config.reacquire_fixes
        self._rejected = [*self._rejected, (time_s, m)][-max(n, 1):]
        if self._rejecting_since is None:
            self._rejecting_since = time_s
        elif time_s - self._rejecting_since >= self.config.reacquire_s:
            self._start(m)
            return True
        return n > 0 and len(self._rejected) == n and self._replay(self._rejected)

    def _lapsed(self, time_s: float) -> bool:
        """Whether the track has already said nofix: no fix for `coast_s`, or odometry alone for
        longer than `odometry_coast_s` (or with a gap of `coast_s`)."""
        return self._last_lock is not None and (time_s - self._last_support > self.config.coast_s
                                                or time_s - self._last_lock > self.config.odometry_coast_s)

    def _displace(self, before: tuple[np.ndarray, np.ndarray], f: np.ndarray, d: Displacement) -> bool:
        """Fuse a displacement since the previous step (stochastic cloning: the previous position
        joins the state, z = now - then, and leaves again); False when it fails its gate."""
        x0, p0 = before
        kf = self._kf
        x = np.concatenate([kf.x, x0[:2]])
        cross = f @ p0[:, :2]                       # covariance of the predicted state with the old position
        p = np.block([[kf.P, cross], [cross.T, p0[:2, :2]]])
        h = np.hstack([np.eye(2), np.zeros((2, 2)), -np.eye(2)])
        r = np.eye(2) * d.sigma_m**2
        y = np.array([d.de, d.dn]) - h @ x
        s = h @ p @ h.T + r
        if float(y @ np.linalg.solve(s, y)) > self.config.odometry_gate_chi2 and np.hypot(*y) > self.config.min_gate_m:
            return False
        gain = p @ h.T @ np.linalg.inv(s)
        keep = np.eye(6) - gain @ h
        p = keep @ p @ keep.T + gain @ r @ gain.T   # Joseph form: stays symmetric and positive
        kf.x, kf.P = (x + gain @ y)[:4], p[:4, :4]
        return True

    def step(self, time_s: float, measurement: Measurement | None,
             displacement: Displacement | None = None, turn_deg: float = 0.0) -> FilterState:
        """Advance to `time_s` (strictly after the previous step; `turn_deg`, the compass's turn
        since, widens the prediction), fuse `displacement` (the motion since the previous step)
        and then `measurement`, each if it passes its gate."""
        time_s = self._check_time(time_s, strict=True)
        accepted, moved, innovation = False, False, None
        if self._kf is None or self._lapsed(time_s):  # no track, or one that already said nofix: nothing to gate on
            if measurement is not None:
                self._start(measurement)
                accepted = True
        else:
            self._kf.P = self._turning(self._kf.P, turn_deg)
            before = (self._kf.x.copy(), self._kf.P.copy())
            f, q = self._motion(time_s - self._time)
            self._kf.predict(F=f, Q=q)
            if displacement is not None:
                moved = self._displace(before, f, displacement)
            if measurement is not None:
                accepted, innovation = self._gate(measurement, self._kf.x[:2], self._kf.P[:2, :2])
                if accepted:
                    self._update(measurement)
                elif measurement.trusted and self._last_lock != self._time:
                    self._start(measurement)
                    accepted = True
                else:
                    accepted = self._reacquired(time_s, measurement)
        self._time = time_s
        if accepted:
            self._last_lock = self._last_support = time_s
            self._rejecting_since, self._rejected = None, []
            status = "lock"
        elif moved:
            self._last_support = time_s
        if not accepted:
            status = "coast" if self._last_lock is not None and not self._lapsed(time_s) else "nofix"
        if status == "nofix":
            return FilterState(time_s, status, accepted, innovation_m=innovation)
        x, p = self._kf.x, self._kf.P
        if not turn_deg:
            self._cruise_mps = float(np.hypot(*x[2:]))
        return FilterState(time_s, status, accepted, moved, e=float(x[0]), n=float(x[1]), ve=float(x[2]),
                           vn=float(x[3]), sigma_m=math.sqrt((p[0, 0] + p[1, 1]) / 2.0), innovation_m=innovation,
                           heading_deg=self._heading, speed_sigma_mps=math.sqrt((p[2, 2] + p[3, 3]) / 2.0))
