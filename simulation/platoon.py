"""Platoons: a scripted leader and N followers, each driven by a model from its own simulated
state (``simulation.policy.Policy``), and their string stability (docs/simulation.md).

The road is straight, flat and single-lane; every car is ``CAR_LENGTH_M`` long and its
position is its front bumper (m along the road). Every step is ``DT_S``.

- **The leader** (vehicle 0) cruises at ``CRUISE_MPS`` for ``LEAD_IN_S``, then the
  perturbation starts (time 0): ``dip`` (−2 m/s² down to 10 m/s, then +1 m/s² back to the
  cruise), ``brake`` (−6 m/s² to a stop, then stopped) or ``sine`` (15 ± 2 m/s, period 10 s),
  for ``RUN_S``. Its speed is the script's at every frame, its acceleration the velocity
  difference over dt and its position the trapezoid integral of its speed, as for a follower.
- **A follower** carries its own history (``Policy.history`` frames) of the columns its motion
  gives: own speed and acceleration, the path gap to its predecessor as the model measures it
  (bumper to bumper plus ``ego_front_m``), the predecessor's speed minus its own and the
  predecessor's acceleration. Every other input is the straight road's constant
  (``simulation.policy.STRAIGHT_ROAD``). All followers of all perturbations of one model move
  together: one ``Policy.step`` (one batched forward) per step; then the gaps, relative speeds
  and predecessor accelerations of the new frame are computed from the new positions, so
  every car moves on what it saw at the frame before.
- **The warm-up**: one follower behind a leader at the cruise speed for ``WARMUP_S``, from a
  gap of ``START_GAP_M`` and a history at rest in that state (speed 15 m/s, acceleration 0,
  relative speed 0). Every follower of the platoon starts with the warmed-up follower's last
  ``history`` frames as its history, and its gap to its predecessor (the model's own
  equilibrium, when it settles: ``Warmup.settled``).
- A follower whose bumper-to-bumper gap reaches 0 has **collided**: its trajectory ends at
  that frame and it stays there, stopped, for the cars behind it. A model that returns a
  non-finite acceleration for any follower ends that platoon run (a **failure**) at that frame.

The metrics (``stability``): each vehicle's peak speed deviation from the cruise speed from time
0 to its end; the amplification ratio of each follower's peak to its predecessor's (the first
follower's to the leader's); the platoon is **string stable** when it has no collision and no
failure and every ratio is at most 1 (``RATIO_TOLERANCE``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simulation.policy import ACCEL, GAP, LEAD_ACCEL, REL_SPEED, SPEED, Policy

DT_S = 0.1
CRUISE_MPS = 15.0
CAR_LENGTH_M = 4.5
START_GAP_M = 30.0  # bumper to bumper: 2 s at the cruise speed
WARMUP_S = 60.0
SETTLE_S = 10.0  # the warm-up's last seconds, over which it must be steady to be settled
SETTLED_MPS = 0.1  # the speed within this of the cruise and the gap's range within
SETTLED_M = 0.5  # this over the last SETTLE_S: settled
LEAD_IN_S = 5.0  # the run's cruise before the perturbation starts
RUN_S = 60.0  # the run after the perturbation starts
PERTURBATIONS = ("dip", "brake", "sine")
CRUISE = "cruise"  # the warm-up's leader: no perturbation
DIP_MPS2, DIP_LOW_MPS, DIP_BACK_MPS2 = -2.0, 10.0, 1.0
BRAKE_MPS2 = -6.0
SINE_MPS, SINE_PERIOD_S = 2.0, 10.0
RATIO_TOLERANCE = 1e-6
DEFAULT_FOLLOWERS = 8


def leader_speed(perturbation: str, t_s: np.ndarray) -> np.ndarray:
    """The leader's scripted speed (m/s) at ``t_s`` (s since the perturbation starts; cruise
    before 0)."""
    t = np.maximum(np.asarray(t_s, np.float64), 0.0)
    if perturbation == "dip":
        down = (CRUISE_MPS - DIP_LOW_MPS) / -DIP_MPS2  # s to the bottom of the dip
        up = (CRUISE_MPS - DIP_LOW_MPS) / DIP_BACK_MPS2  # s back to the cruise
        fall, rise = np.minimum(t, down), np.clip(t - down, 0.0, up)
        return CRUISE_MPS + DIP_MPS2 * fall + DIP_BACK_MPS2 * rise
    if perturbation == "brake":
        return CRUISE_MPS + BRAKE_MPS2 * np.minimum(t, CRUISE_MPS / -BRAKE_MPS2)
    if perturbation == "sine":
        return CRUISE_MPS + SINE_MPS * np.sin(2 * np.pi * t / SINE_PERIOD_S)
    if perturbation == CRUISE:
        return np.full(t.shape, CRUISE_MPS)
    raise ValueError(f"unknown perturbation {perturbation!r}; known: {list(PERTURBATIONS)}")


def run_time_s(lead_in_s: float = LEAD_IN_S, run_s: float = RUN_S, dt: float = DT_S):
    """``(T,)`` s since the perturbation starts, one per frame, from ``-lead_in_s``."""
    lead, n = round(lead_in_s / dt), round(run_s / dt)
    return (np.arange(lead + n + 1) - lead) * dt


@dataclass(frozen=True)
class Start:
    """The followers' common history at the run's first frame, each ``(h,)`` oldest first:
    own speed (m/s) and acceleration (m/s²), bumper-to-bumper gap (m), predecessor's speed
    minus own (m/s), predecessor's acceleration (m/s²)."""

    speed: np.ndarray
    accel: np.ndarray
    gap: np.ndarray
    rel_speed: np.ndarray
    lead_accel: np.ndarray

    @classmethod
    def at_rest(cls, h: int, speed: float = CRUISE_MPS, gap: float = START_GAP_M) -> Start:
        """Cruising at ``speed`` behind a car at the same speed, ``gap`` m ahead, for ``h``
        frames."""
        z = np.zeros(h)
        return cls(z + speed, z.copy(), z + gap, z.copy(), z.copy())


@dataclass
class Platoon:
    """One platoon run. Vehicle 0 is the leader, 1..N the followers; arrays over the run's
    frames ``time_s`` ``(T,)`` (s since the perturbation starts): ``position_m`` (front
    bumper), ``speed_mps``, ``accel_mps2`` ``(N + 1, T)``, ``gap_m`` ``(N, T)`` (follower i +
    1's bumper-to-bumper gap to its predecessor), NaN after a follower's ``end`` (its last
    frame). ``collided`` ``(N,)``; ``failed_at`` the frame a non-finite prediction ended the
    run (-1: none)."""

    perturbation: str
    time_s: np.ndarray
    position_m: np.ndarray
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    gap_m: np.ndarray
    end: np.ndarray
    collided: np.ndarray
    failed_at: int = -1

    @property
    def followers(self) -> int:
        return len(self.gap_m)

    @property
    def failed(self) -> bool:
        return self.failed_at >= 0


def drive(
    policy: Policy,
    perturbations: list[str],
    followers: int,
    start: Start,
    ego_front_m: float,
    time_s: np.ndarray,
    dt: float = DT_S,
) -> list[Platoon]:
    """One platoon of ``followers`` per perturbation (the leader's script over ``time_s``),
    every follower from ``start``, the leader at 0 m at the first frame, follower i at ``i *
    (CAR_LENGTH_M + start.gap[-1])`` behind it; all stepped together (module docstring)."""
    h, P, N = policy.history, len(perturbations), followers
    T = len(time_s)
    H = h - 1 + T  # the followers' history before the first frame, then the run
    f = h - 1  # the run's first frame in the arrays
    v = np.zeros((P, N + 1, H))
    a = np.zeros((P, N + 1, H))
    x = np.zeros((P, N + 1, H))
    gap, rel, lead_a = (np.zeros((P, N, H)) for _ in range(3))
    # The leader: its script (the frames before the run are the followers' history only).
    v[:, 0, f:] = np.stack([leader_speed(p, time_s) for p in perturbations])
    a[:, 0, f + 1 :] = np.diff(v[:, 0, f:], axis=1) / dt
    x[:, 0, f + 1 :] = np.cumsum((v[:, 0, f + 1 :] + v[:, 0, f:-1]) / 2 * dt, axis=1)
    for given, arr in ((start.speed, v[:, 1:]), (start.accel, a[:, 1:]), (start.gap, gap),
                       (start.rel_speed, rel), (start.lead_accel, lead_a)):  # fmt: skip
        arr[:, :, : f + 1] = given[-h:]
    x[:, 1:, f] = -np.arange(1, N + 1) * (CAR_LENGTH_M + start.gap[-1])
    end = np.full((P, N), H - 1)
    live = np.ones((P, N), bool)  # driving: not collided, run not failed
    wreck = np.zeros((P, N), bool)  # collided: stays where it stopped
    failed_at = np.full(P, -1)
    for k in range(f, H - 1):
        pi, fi = np.nonzero(live)
        if pi.size:
            s = slice(k - h + 1, k + 1)
            w = policy.window({SPEED: v[pi, fi + 1, s], ACCEL: a[pi, fi + 1, s],
                               GAP: gap[pi, fi, s] + ego_front_m, REL_SPEED: rel[pi, fi, s],
                               LEAD_ACCEL: lead_a[pi, fi, s]})  # fmt: skip
            act = policy.step(w, v[pi, fi + 1, k], dt)
            bad = np.unique(pi[act.failed])
            failed_at[bad] = k - f
            ok = ~np.isin(pi, bad)
            end[live & np.isin(np.arange(P), bad)[:, None]] = k
            live[bad] = False
            pi, fi, vn, an = pi[ok], fi[ok], act.speed_mps[ok], act.accel_mps2[ok]
            x[pi, fi + 1, k + 1] = x[pi, fi + 1, k] + (v[pi, fi + 1, k] + vn) / 2 * dt
            v[pi, fi + 1, k + 1], a[pi, fi + 1, k + 1] = vn, an
        x[:, 1:, k + 1][wreck] = x[:, 1:, k][wreck]  # speed and acceleration stay 0
        gap[:, :, k + 1] = x[:, :-1, k + 1] - CAR_LENGTH_M - x[:, 1:, k + 1]
        rel[:, :, k + 1] = v[:, :-1, k + 1] - v[:, 1:, k + 1]
        lead_a[:, :, k + 1] = a[:, :-1, k + 1]
        hit = live & (gap[:, :, k + 1] <= 0)
        end[hit] = k + 1
        live[hit], wreck[hit] = False, True
    out = []
    for p, name in enumerate(perturbations):
        ends = np.concatenate([[H - 1], end[p]])  # the leader drives to the last frame
        after = np.arange(H)[None, :] > ends[:, None]  # (N + 1, H)

        def cut(arr, mask):
            return np.where(mask, np.nan, arr)[:, f:]

        out.append(Platoon(name, time_s, cut(x[p], after), cut(v[p], after), cut(a[p], after),
                           cut(gap[p], after[1:]), ends - f, wreck[p].copy(),
                           int(failed_at[p])))  # fmt: skip
    return out


@dataclass(frozen=True)
class Warmup:
    """The warm-up's end (module docstring): the follower's ``start`` history, its final
    bumper-to-bumper ``gap_m`` and ``speed_mps``, the range of its gap (m) and the largest
    speed deviation from the cruise (m/s) over the last ``SETTLE_S``; ``collided_s`` or
    ``failed_s`` (s into the warm-up) when it collided or the model returned a non-finite
    acceleration: then there is no platoon."""

    start: Start
    gap_m: float
    speed_mps: float
    gap_range_m: float
    speed_off_mps: float
    collided_s: float | None = None
    failed_s: float | None = None

    @property
    def problem(self) -> str:
        """Why there is no platoon ("" when there is one)."""
        if self.failed_s is not None:
            return (f"the model returned a non-finite acceleration {self.failed_s:.1f} s into "
                    "the warm-up")  # fmt: skip
        if self.collided_s is not None:
            return f"the follower collided {self.collided_s:.1f} s into the warm-up"
        return ""

    @property
    def settled(self) -> bool:
        return not self.problem and (
            self.speed_off_mps <= SETTLED_MPS and self.gap_range_m <= SETTLED_M
        )


def warm_up(policy: Policy, ego_front_m: float, warmup_s: float = WARMUP_S) -> Warmup:
    """One follower behind a cruising leader for ``warmup_s`` from ``START_GAP_M``."""
    h = policy.history
    (p,) = drive(policy, [CRUISE], 1, Start.at_rest(h), ego_front_m, run_time_s(warmup_s, 0.0))
    return settle(p, h, warmup_s)


def settle(p: Platoon, h: int, warmup_s: float = WARMUP_S) -> Warmup:
    """The warm-up's end from its run ``p`` (one follower behind a cruising leader, ``time_s``
    from ``-warmup_s`` to 0): the last ``h`` frames as the start history; also the end of a
    warm-up driven elsewhere (drivecast sumo's SUMO-IDM, in SUMO)."""
    e = int(p.end[1])
    at = float(p.time_s[e] + warmup_s)
    v, acc, g = p.speed_mps[1, : e + 1], p.accel_mps2[1, : e + 1], p.gap_m[0, : e + 1]
    lead_v, lead_a = p.speed_mps[0, : e + 1], p.accel_mps2[0, : e + 1]
    last = max(1, round(SETTLE_S / DT_S))
    start = Start(v[-h:], acc[-h:], g[-h:], (lead_v - v)[-h:], lead_a[-h:])
    return Warmup(start, float(g[-1]), float(v[-1]), float(np.ptp(g[-last:])),
                  float(np.abs(v[-last:] - CRUISE_MPS).max()),
                  at if p.collided[0] else None, at if p.failed else None)  # fmt: skip


@dataclass(frozen=True)
class Stability:
    """A platoon's metrics (module docstring): ``peak_mps`` ``(N + 1,)`` the leader's then each
    follower's peak |speed - cruise| from time 0 (m/s), ``ratios`` ``(N,)``, ``min_gap_m``
    ``(N,)`` each follower's smallest bumper-to-bumper gap from time 0."""

    peak_mps: np.ndarray
    ratios: np.ndarray
    min_gap_m: np.ndarray
    collisions: int
    failed: bool

    @property
    def string_stable(self) -> bool:
        return (not self.collisions and not self.failed
                and not np.any(self.ratios > 1 + RATIO_TOLERANCE))  # fmt: skip

    @property
    def largest_ratio(self) -> float:
        finite = self.ratios[~np.isnan(self.ratios)]
        return float(finite.max()) if finite.size else float("nan")


def peak_deviations(speed_mps: np.ndarray, time_s: np.ndarray, cruise: float = CRUISE_MPS):
    """``(V,)`` each row's largest |speed - cruise| at ``time_s >= 0`` (NaN frames skipped;
    NaN for a row with none)."""
    d = np.abs(np.asarray(speed_mps)[:, np.asarray(time_s) >= 0] - cruise)
    out = np.full(len(d), np.nan)
    has = ~np.all(np.isnan(d), axis=1)
    out[has] = np.nanmax(d[has], axis=1)
    return out


def amplification(peak_mps: np.ndarray) -> np.ndarray:
    """``(V - 1,)`` each peak over the one before it: ``peak[i] / peak[i - 1]``; inf where only
    the predecessor's is 0, NaN where both are (nothing to amplify)."""
    peak = np.asarray(peak_mps, np.float64)
    num, den = peak[1:], peak[:-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0),
                        np.where(num > 0, np.inf, np.nan))  # fmt: skip


def stability(p: Platoon) -> Stability:
    peak = peak_deviations(p.speed_mps, p.time_s)
    gaps = p.gap_m[:, p.time_s >= 0]
    with np.errstate(all="ignore"):
        low = np.array([np.nanmin(g) if np.any(~np.isnan(g)) else np.nan for g in gaps])
    return Stability(peak, amplification(peak), low, int(p.collided.sum()), p.failed)


def verdict(warm: Warmup, p: Platoon | None) -> tuple[bool | None, str]:
    """Whether the platoon is string stable (None: not judged) and why, in words: a platoon
    is judged only from a settled warm-up (else its peaks are the model's own drift)."""
    if p is None:
        return None, f"no platoon: {warm.problem}"
    s = stability(p)
    if p.failed:
        return False, (f"failed: a non-finite acceleration at {p.time_s[p.failed_at]:.1f} s")
    if s.collisions:
        return False, f"no: {s.collisions} of {p.followers} followers collided"
    if not warm.settled:
        return None, f"not judged: the warm-up did not settle (largest ratio {s.largest_ratio:.2f})"
    if not s.string_stable:
        return False, f"no: largest ratio {s.largest_ratio:.2f}"
    return True, f"yes: largest ratio {s.largest_ratio:.2f}"
