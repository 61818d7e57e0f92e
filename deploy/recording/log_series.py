"""Turn the MCAP log of a networked run into the same :class:`Series` the simulator produces.

Samples are aligned on the agents' tick index ``k`` (they all tick on one
clock). The vehicles' states (the world's, or a bridge's: the ground truth)
give positions; a bridge stamps its states with Unix time (when the autopilot made the fix), and they
are put on the mission's ticks through the recorder's receive time of the latest clock sample (the
vehicle's states before and after the mission are left out, not counted); each agent's telemetry gives
what it believed and did (estimate, gamma, z, inputs, the zeta it tracked). A robot is *running* from its
first telemetry (warm-up included) to its last (to the end of the log if that came within
``END_GRACE_S`` of it: the shutdown, not the robot, ended it), and on every tick a neighbour's telemetry lists
it among its live edges (its own may not reach the recorder), and *alive* (part of the swarm's
shape) while running and not disabled. A tick an agent skipped has no estimate from it: the
invariant is judged only on ticks where every running robot reported.

A log may hold anything a peer sent that passed the recorder's checks, and a run whose recorder was
restarted has several segments (``swarm.mcap``, ``swarm.1.mcap``, ...). So the segments are streamed,
never loaded whole, into arrays sized by the scenario (its robots, its ticks from the warm-up to the
end); a message of another robot, a tick or time outside the run, or one the reader cannot use is
counted in the facts (``ignored``) and left out: memory and time are bounded by the scenario, not by
what is in the log.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from swarmshape.core.vehicle import output, rear_axle_from_output
from swarmshape.metrics import Series
from swarmshape.protocol import Keys, ProtocolError
from swarmshape.scenario import Scenario

from .mcap_log import read_messages

# a robot whose last telemetry came this close to the log's last tick ran to the end of the run (log_series)
END_GRACE_S = 0.1
GAP_MIN_S = 1.0  # mission seconds in which no robot's telemetry was recorded that make a gap in the log
# A robot's ticks in the log may run ahead of the wall time between its records (times the run's speed) by this much:
# its clock may be ahead of the world's by clock.MAX_AHEAD_S, and its messages are held up on the way unevenly.
AHEAD_SLACK_S = 1.0
RESTART_AFTER = 25  # records refused in a row, in order among themselves, after which the order restarts from them


class TickOrder:
    """Each robot's records (its telemetry, its vehicle's states) taken in time order, once per tick, no further
    ahead than the wall time since its last one allows: a record for a tick taken already or before it is
    ``not_newer``, one too far ahead ``ahead_of_time``. The first version took every record, and telemetry and
    states forged for past ticks went into the summary (issue 33: 4.9/6.0 m, the truth 0.34/0.10 m). A forged
    record ahead costs at most AHEAD_SLACK_S of that robot's honest ones; and ``RESTART_AFTER`` refused records in
    order among themselves (a robot's own, behind a forged first one) restart the order from them."""

    def __init__(self, rate_hz: float, speed: float | None) -> None:
        self.rate_hz, self.speed = rate_hz, speed  # speed None: a lock-step run, as fast as its agents answer
        self._last: dict[int, tuple[int, int]] = {}  # robot -> (tick, log time ns) of the last record taken
        self._refused: dict[int, tuple[int, int, int]] = {}  # robot -> (records, tick, log time) refused in order

    def _ahead_ok(self, k: int, since: tuple[int, int], log_time: int) -> bool:
        if self.speed is None:
            return True
        wall = max(0, log_time - since[1]) / 1e9
        return k <= since[0] + math.ceil((wall * self.speed + AHEAD_SLACK_S) * self.rate_hz)

    def take(self, r: int, k: int, log_time: int) -> None:
        """Take robot ``r``'s record of tick ``k`` (received at ``log_time``) or raise ProtocolError."""
        last = self._last.get(r)
        if last is None or (k > last[0] and self._ahead_ok(k, last, log_time)):
            self._last[r] = (k, log_time)
            self._refused.pop(r, None)
            return
        run = self._refused.get(r)
        n = run[0] + 1 if run is not None and k > run[1] and self._ahead_ok(k, run[1:], log_time) else 1
        self._refused[r] = (n, k, log_time)
        if n >= RESTART_AFTER:
            self._last[r] = (k, log_time)
            del self._refused[r]
            return
        raise ProtocolError("not_newer" if k <= last[0] else "ahead_of_time")


def segments(path: Path) -> list[Path]:
    """``path`` and the segments a restarted recorder wrote after it (``swarm.1.mcap``, ...), in order."""
    out, n = [path], 1
    while (nxt := path.with_suffix(f".{n}{path.suffix}")).exists():
        out.append(nxt)
        n += 1
    return [p for p in out if p.exists()]


def series_from_log(path: Path | Sequence[Path], sc: Scenario, every: int = 1,
                    speed: float | None = 1.0) -> tuple[Series, dict]:
    """Read the log at ``path`` (and its later segments, or the given list of segments); ``every`` keeps one tick
    in ``every``; ``speed``: the run's (None: lock-step, as fast as the agents answer). Returns the series and log
    facts."""
    paths = segments(Path(path)) if isinstance(path, (str, Path)) else [Path(p) for p in path]
    keys = Keys(sc.name)
    ids = sorted(sc.ids)
    col = {rid: r for r, rid in enumerate(ids)}
    dt = 1.0 / sc.rate_hz
    k_lo, k_hi = math.floor(-sc.warmup_s / dt) - 1, math.ceil(sc.duration_s / dt) + 1  # ticks a run can have
    T, N = k_hi + 1, len(ids)  # rows for k = 0 .. k_hi
    nan = np.nan
    x, u = np.full((T, N, 4), nan), np.full((T, N, 2), nan)
    q, est = np.full((T, N, 2), nan), np.full((T, N, 5), nan)
    gamma, z = np.full((T, N, 6), nan), np.full((T, N, 6), nan)
    x_true = np.full((T, N, 4), nan)
    moving = np.zeros((T, N), dtype=bool)
    blocked = np.zeros((T, N), dtype=bool)  # the safety filter held the robot back (its telemetry's stats)
    zeta = np.full((T, N, 5), nan)  # the desired shape each robot tracked; the series has the median
    reported = np.zeros((T, N), dtype=bool)
    listed = np.zeros((T, N), dtype=bool)  # a robot a reporting neighbour listed among its live edges at that tick
    first_k = np.full(N, np.iinfo(np.int64).max)  # each robot's first telemetry tick, warm-up included
    disabled_at = np.full(N, np.inf)
    ignored: Counter[str] = Counter()
    silent: list[dict[str, Any]] = []  # robots a lock-step world stopped waiting for, and when
    spans: list[tuple[int, int] | None] = []  # each segment's telemetry ticks
    facts: dict[str, Any] = {"log_complete": True, "telemetry_messages": 0, "channels": 0}
    telemetry_order, state_order = TickOrder(sc.rate_hz, speed), TickOrder(sc.rate_hz, speed)
    bridge_order = TickOrder(1000.0, speed)  # a bridge's states, stamped in Unix time, in order by the millisecond
    clock_offset: float | None = None  # Unix time minus mission time, by the latest clock sample's receive time
    # each bridged robot's vehicle statuses: how many, how many said its commands were refused, its latest drops
    vehicles: dict[str, dict[str, Any]] = {}  # by robot id, as summary.json has it

    def robot_of(topic: str) -> int:
        rid = keys.robot_id(topic)
        if rid not in col:
            raise ProtocolError("unknown_robot")
        return col[rid]

    def tick_of(t: Any) -> int:
        if not (isinstance(t, (int, float)) and math.isfinite(t) and k_lo * dt <= t <= k_hi * dt):
            raise ProtocolError("time_outside_run")
        return int(round(t / dt))

    for seg in paths:
        seg_facts: dict[str, Any] = {}
        lo = hi = None
        for topic, log_ns, m in read_messages(seg, seg_facts):
            kind = topic.rsplit("/", 1)[-1]
            try:
                if topic == keys.clock:
                    clock_offset = log_ns * 1e-9 - float(m["t"])
                    continue
                if kind == "telemetry" and topic.startswith(f"{keys.prefix}/robot/"):
                    r = robot_of(topic)
                    k = m["k"]
                    if not (isinstance(k, int) and k_lo <= k <= k_hi):
                        raise ProtocolError("tick_outside_run")
                    telemetry_order.take(r, k, log_ns)
                    first_k[r] = min(first_k[r], k)
                    lo, hi = (k, k) if lo is None else (min(lo, k), max(hi, k))
                    facts["telemetry_messages"] += 1
                    if k < 0:
                        continue
                    qq = np.array(m["q"], dtype=float)
                    rear = rear_axle_from_output(qq, np.array(m["heading"]), np.array(m["steering"]), sc.vehicle)
                    x[k, r] = [rear[0], rear[1], m["heading"], m["steering"]]
                    u[k, r] = [m["speed"], m["steer_rate"]]
                    q[k, r], est[k, r] = qq, m["estimate"]
                    gamma[k, r], z[k, r] = m["gamma"], m["z"]
                    reported[k, r] = True
                    listed[k, [col[j] for j in m.get("neighbours", ()) if j in col]] = True
                    moving[k, r] = m["mode"] == "tracking"
                    blocked[k, r] = m["stats"].get("held_back") is True
                    zeta[k, r] = m["zeta"]
                elif kind == "state" and topic.startswith(f"{keys.prefix}/robot/"):
                    r, t = robot_of(topic), m["t"]  # ground truth: the vehicle's own state stream
                    if m.get("source") == "bridge":  # at the vehicle's own rate: in time order, by the millisecond
                        bridge_order.take(r, round(t * 1000), log_ns)  # t is finite: the recorder decoded it
                        t = t - clock_offset if clock_offset is not None else math.nan
                        if not k_lo * dt <= t <= k_hi * dt:
                            continue  # the vehicle before or after the mission
                        k = tick_of(t)
                    else:
                        k = tick_of(t)
                        state_order.take(r, k, log_ns)
                    if k >= 0:
                        x_true[k, r] = [m["x"], m["y"], m["heading"], m["steering"]]
                elif kind == "vehicle" and topic.startswith(f"{keys.prefix}/robot/"):
                    v = vehicles.setdefault(str(ids[robot_of(topic)]), {"statuses": 0, "refusing": 0, "drops": {}})
                    v["statuses"] += 1
                    v["refusing"] += m.get("ready") == "refusing"
                    v["drops"] = dict(m.get("drops") or {})
                elif topic == keys.events and m["kind"] == "disable":
                    rid = m["detail"]["robot"]
                    if rid not in col:
                        raise ProtocolError("unknown_robot")
                    t = m["t"]
                    tick_of(t)
                    disabled_at[col[rid]] = min(disabled_at[col[rid]], t)
                elif topic == keys.events and m["kind"] == "lockstep_silent":  # the world went on without them
                    robots = [int(r) for r in m["detail"]["robots"]]
                    tick_of(m["t"])
                    silent.extend({"robot": r, "t": round(float(m["t"]), 4)} for r in robots[:len(ids)])
            except ProtocolError as exc:
                ignored[f"{kind}.{exc.reason}"] += 1
            except (KeyError, TypeError, ValueError, IndexError):  # a message this reader cannot use
                ignored[f"{kind}.unreadable"] += 1
        facts["log_complete"] = facts["log_complete"] and seg_facts.get("complete", False)
        facts["channels"] = max(facts["channels"], seg_facts.get("topics", 0))
        spans.append(None if lo is None else (lo, hi))
    have = np.nonzero(reported.any(axis=1))[0]
    if not len(have):
        raise ValueError(f"{paths[0]}: no agent telemetry after mission start; did the agents run?")
    k0, k1 = int(have[0]), int(have[-1])
    rows = np.arange(k0, k1 + 1, every)
    x, u, q, est, gamma, z = (a[rows] for a in (x, u, q, est, gamma, z))
    x_true, moving, reported, listed = x_true[rows], moving[rows], reported[rows], listed[rows]
    blocked = blocked[rows]
    # each tick's desired shape is the one most robots tracked: no one robot's report (its own, or forged on its key)
    # moves what the swarm is judged against (the robots of a run all track the same, so it is theirs to the bit)
    zeta = _median(zeta[rows])
    truth = np.isfinite(x_true).all(axis=-1)
    x[truth] = x_true[truth]
    q[truth] = output(x_true[truth], sc.vehicle)
    T = len(rows)
    running = np.zeros((T, N), dtype=bool)
    grace = math.ceil(END_GRACE_S / (every * dt))
    for r in range(N):
        got = np.nonzero(reported[:, r])[0]
        if len(got):
            # from its first telemetry, warm-up included: a robot that skipped the mission's first ticks under
            # load was running all the same, and its edges are in its neighbours' estimates
            first = 0 if first_k[r] < k0 else got[0]
            # to the end if it reported until nearly then: its last telemetry was lost to the shutdown, and
            # without it the last samples' true shape was that of the robots whose last telemetry came
            last = T - 1 if got[-1] >= T - 1 - grace else got[-1]
            running[first:last + 1, r] = True
    # and wherever a neighbour listed it live: it ran, whether or not its telemetry reached the recorder (a host
    # whose routes to the recorder's were lost), so a tick without its report is incomplete, not one of fewer robots
    running |= listed
    t = rows * dt
    # ticks a running robot did not report: hold its last sample for the shape and the plots; gamma and z
    # stay missing so the invariant is judged on complete ticks only
    for i in range(1, T):
        for arr in (x, u, q, est):
            gap = running[i] & np.isnan(arr[i]).any(axis=-1)
            arr[i, gap] = arr[i - 1, gap]
    alive = running & (t[:, None] < disabled_at[None, :] - 1e-9)
    for i in range(1, T):
        if np.isnan(zeta[i]).any():
            zeta[i] = zeta[i - 1]
    s = Series(ids=ids, t=t, x=x, u=u, q=q, estimate=est, gamma=gamma, z=z, alive=alive, running=running,
               moving=moving, zeta=zeta, blocked=blocked, meta={"source": str(paths[0])})
    facts["missing_telemetry"] = int((running & ~reported).sum())
    facts["segments"] = len(paths)
    facts["log_gaps_s"] = log_gaps([sp for sp in spans if sp is not None], dt, rows[reported.any(axis=1)], every)
    facts["ignored"] = dict(ignored)
    facts["vehicles"] = vehicles
    if silent:
        facts["lockstep_silent"] = silent[:1000]
    return s, facts


def _median(zeta: np.ndarray) -> np.ndarray:
    """Per tick, the median over robots of the shapes they reported (NaN where none did), without numpy's warning
    for a tick of none."""
    out = np.full(zeta.shape[::2], np.nan)
    some = ~np.isnan(zeta).all(axis=(1, 2))
    out[some] = np.nanmedian(zeta[some], axis=1)
    return out


def log_gaps(spans: list[tuple[int, int]], dt: float, heard: np.ndarray, every: int = 1) -> list[list[float]]:
    """The mission-time intervals ``[start, end]`` the log holds nothing of: between consecutive segments (a recorder
    restart), and of at least GAP_MIN_S in which no robot's telemetry was recorded (``heard``: the ticks some robot's
    was; a router that froze, a recorder that missed it)."""
    gaps = [(a[1] + 1, b[0]) for a, b in zip(spans, spans[1:], strict=False) if b[0] > a[1] + 1]
    gaps += [(int(a) + every, int(b)) for a, b in zip(heard, heard[1:], strict=False)
             if (b - a) * dt >= GAP_MIN_S + every * dt]
    merged: list[list[int]] = []
    for a, b in sorted(gaps):
        if merged and a <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], b)
        else:
            merged.append([a, b])
    return [[round(a * dt, 4), round(b * dt, 4)] for a, b in merged]
