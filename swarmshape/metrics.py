"""A run as time series, and its summary: the same schema for `swarm sim` and `swarm run`.

:class:`Series` is what both the in-process simulator and the MCAP log of a
networked run turn into; :func:`summarize` computes ``summary.json`` from it,
so the two are compared by one piece of code.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .core.safety import SafetyParams, contacts_at
from .core.shape import SHAPE_NAMES, abstract_shape, shape_error

CHANNEL_NAMES = ("q_x", "q_y", "2dxdy", "dx2-dy2", "px2", "py2")


@dataclass
class Series:
    """Samples at times ``t`` (mission time, s) of ``N`` robots; NaN where a robot has no sample."""

    ids: list[int]
    t: np.ndarray  # (T,)
    x: np.ndarray  # (T, N, 4) vehicle state
    u: np.ndarray  # (T, N, 2) input (v, omega)
    q: np.ndarray  # (T, N, 2) virtual points
    estimate: np.ndarray  # (T, N, 5) each robot's shape estimate
    gamma: np.ndarray  # (T, N, 6)
    z: np.ndarray  # (T, N, 6)
    alive: np.ndarray  # (T, N) bool: part of the swarm's shape (not disabled, joined)
    running: np.ndarray  # (T, N) bool: its estimator runs (the invariant is over these)
    moving: np.ndarray  # (T, N) bool
    zeta: np.ndarray  # (T, 5) the desired shape the robots were tracking
    meta: dict[str, Any] = field(default_factory=dict)
    blocked: np.ndarray | None = None  # (T, N) bool: the safety filter held the robot back (core.safety.blocked)

    def true_shape(self) -> np.ndarray:
        """``Phi`` of the alive robots' points at each sample."""
        out = np.full((len(self.t), 5), np.nan)
        for k in range(len(self.t)):
            m = self.alive[k] & np.all(np.isfinite(self.q[k]), axis=1)
            if m.sum() >= 2:
                out[k] = abstract_shape(self.q[k, m])
        return out

    def save_npz(self, path: Path) -> None:
        np.savez_compressed(path, ids=np.array(self.ids), t=self.t, x=self.x, u=self.u, q=self.q,
                            estimate=self.estimate, gamma=self.gamma, z=self.z, alive=self.alive,
                            running=self.running, moving=self.moving, zeta=self.zeta,
                            true_shape=self.true_shape(),
                            **({} if self.blocked is None else {"blocked": self.blocked}))

    @classmethod
    def load_npz(cls, path: Path) -> Series:
        d = np.load(path)
        return cls(ids=[int(i) for i in d["ids"]], t=d["t"], x=d["x"], u=d["u"], q=d["q"],
                   estimate=d["estimate"], gamma=d["gamma"], z=d["z"], alive=d["alive"], running=d["running"],
                   moving=d["moving"], zeta=d["zeta"], blocked=d.get("blocked"))


def _per_shape(values: np.ndarray) -> dict[str, float]:
    return {name: float(v) for name, v in zip(SHAPE_NAMES, values, strict=True)}


def invariant_per_tick(s: Series) -> np.ndarray:
    """``|mean(gamma) - mean(z)|`` per tick and channel over the running robots, (T, 6); NaN on a tick where a
    running robot's sample is missing (the sum over robots is not defined there) or none runs."""
    out = np.full((len(s.t), 6), np.nan)
    for k in range(len(s.t)):
        m = s.running[k]
        if m.any() and np.all(np.isfinite(s.gamma[k, m])):
            out[k] = np.abs(s.gamma[k, m].mean(axis=0) - s.z[k, m].mean(axis=0))
    return out


def on_field(s: Series) -> np.ndarray:
    """(T, N): the robots whose body is on the field: from their first running sample on, failed ones included (a
    failed robot stops where it is), and only where their position is known."""
    return np.logical_or.accumulate(s.running, axis=0) & np.all(np.isfinite(s.q), axis=2)


def safety_facts(s: Series, p: SafetyParams, radius: np.ndarray) -> dict[str, Any]:
    """What the world judges of contact over a run (core.safety.contacts_at on every sample): the closest approach
    of any two robots' points, and how many times two robots' discs came to overlap, one left the fence or touched
    an obstacle (each counted once when it begins); and the robot-seconds the filter held robots back."""
    field_ = on_field(s)
    closest, before = np.inf, (set(), set(), set())
    counts = [0, 0, 0]
    for k in range(len(s.t)):
        now = contacts_at(s.q[k], field_[k], radius, p)
        closest = min(closest, now.closest)
        for n, (was, new) in enumerate(zip(before, (now.touching, now.outside, now.hitting), strict=True)):
            counts[n] += len(new - was)
        before = (now.touching, now.outside, now.hitting)
    dt = float(np.median(np.diff(s.t))) if len(s.t) > 1 else 0.0
    blocked = s.blocked if s.blocked is not None else np.zeros_like(s.moving)
    longest = 0
    for col in blocked.T:  # the longest run of samples one robot was held back
        run = 0
        for b in col:
            run = run + 1 if b else 0
            longest = max(longest, run)
    return {"min_separation_m": float(closest) if np.isfinite(closest) else None,
            "collisions": counts[0], "fence_violations": counts[1], "obstacle_hits": counts[2],
            "blocked_robot_s": round(float(blocked.sum()) * dt, 3), "blocked_longest_s": round(longest * dt, 3)}


def summarize(s: Series, *, scenario: str, duration_s: float, rate_hz: float, wall_s: float,
              metric_start_s: float, extra: dict[str, Any] | None = None,
              safety: tuple[SafetyParams, np.ndarray] | None = None) -> dict[str, Any]:
    """The ``summary.json`` of a run (keys fixed by the issue; NaN becomes null); ``safety``: the swarm's safety
    parameters and each robot's radius, for the contact facts (:func:`safety_facts`)."""
    a = s.true_shape()
    win = (s.t >= metric_start_s) & np.all(np.isfinite(a), axis=1)
    if win.any():
        err = shape_error(s.zeta[win], a[win])
        rms = np.sqrt(np.mean(err**2, axis=0))
        est_err = np.abs(shape_error(s.estimate[win], a[win][:, None, :]))
        est_err = np.where(s.alive[win][..., None], est_err, np.nan)
        est_max = np.nanmax(est_err.reshape(-1, 5), axis=0)
    else:
        rms = est_max = np.full(5, np.nan)
    per_tick = invariant_per_tick(s)
    per_tick = per_tick[np.isfinite(per_tick).all(axis=1)]
    inv = per_tick.max(axis=0) if len(per_tick) else np.zeros(6)
    # robots that ran but never moved: a start that locked them out, or a fault before the start
    never_moved = [i for i, ran, moved in zip(s.ids, s.running.any(axis=0), s.moving.any(axis=0), strict=True)
                   if ran and not moved] if len(s.t) else []
    alive_end = [i for i, al in zip(s.ids, s.alive[-1], strict=True) if al] if len(s.t) else []
    out = {
        "scenario": scenario,
        "robots": len(s.ids),
        "alive_at_end": alive_end,
        "never_moved": never_moved,
        "duration_s": duration_s,
        "rate_hz": rate_hz,
        "wall_s": round(wall_s, 3),
        "metric_window_s": [metric_start_s, float(s.t[-1]) if len(s.t) else None],
        "tracking_rms": _per_shape(rms),
        "estimator_max_error": _per_shape(est_max),
        "invariant_max_abs": {name: float(v) for name, v in zip(CHANNEL_NAMES, inv, strict=True)},
        # the same over all channels, as a distribution over ticks: transients (a robot's edges timing out
        # one tick apart at its two ends) show in the max, steady behaviour in the p99
        "invariant_p99": float(np.percentile(per_tick.max(axis=1), 99)) if len(per_tick) else 0.0,
        "invariant_ticks": int(len(per_tick)),
    }
    if safety is not None:
        out.update(safety_facts(s, *safety))
    if extra:
        out.update(extra)
    return out


def write_summary(summary: dict[str, Any], path: Path) -> None:
    def clean(v):
        if isinstance(v, float) and not np.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v

    path.write_text(json.dumps(clean(summary), indent=2) + "\n")
