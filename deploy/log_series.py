"""Turn the MCAP log of a networked run into the same :class:`Series` the simulator produces.

Samples are aligned on the agents' tick index ``k`` (they all tick on one
clock). The vehicles' states (the world's, or a bridge's: the ground truth)
give positions; each agent's telemetry gives what it believed and did
(estimate, gamma, z, inputs, the zeta it tracked). A robot is *running* from its
first telemetry (warm-up included) to its last and *alive* (part of the swarm's shape) while
running and not disabled. A tick an agent skipped has no estimate from it: the
invariant is judged only on ticks where every running robot reported.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from swarmshape.core.vehicle import output, rear_axle_from_output
from swarmshape.metrics import Series
from swarmshape.protocol import Keys
from swarmshape.scenario import Scenario

from .mcap_log import load_log


def series_from_log(path: Path, sc: Scenario, every: int = 1) -> tuple[Series, dict]:
    """Read the log at ``path``; ``every`` keeps one tick in ``every``. Returns the series and log facts."""
    log = load_log(path)
    keys = Keys(sc.name)
    ids = sorted(sc.ids)
    dt = 1.0 / sc.rate_hz
    tel = {rid: log.messages.get(keys.telemetry(rid), []) for rid in ids}
    ks = [m["k"] for msgs in tel.values() for m in msgs if m["k"] >= 0]
    facts = {"log_complete": log.complete, "telemetry_messages": sum(len(v) for v in tel.values()),
             "channels": len(log.messages)}
    if not ks:
        raise ValueError(f"{path}: no agent telemetry after mission start; did the agents run?")
    k0, k1 = min(ks), max(ks)
    grid = np.arange(k0, k1 + 1, every)
    T, N = len(grid), len(ids)
    nan = np.nan
    x, u = np.full((T, N, 4), nan), np.full((T, N, 2), nan)
    q, est = np.full((T, N, 2), nan), np.full((T, N, 5), nan)
    gamma, z = np.full((T, N, 6), nan), np.full((T, N, 6), nan)
    running = np.zeros((T, N), dtype=bool)
    moving = np.zeros((T, N), dtype=bool)
    zeta = np.full((T, 5), nan)
    reported = np.zeros((T, N), dtype=bool)
    for r, rid in enumerate(ids):
        for m in tel[rid]:
            k = m["k"]
            if k < k0 or (k - k0) % every:
                continue
            i = (k - k0) // every
            qq = np.array(m["q"])
            rear = rear_axle_from_output(qq, np.array(m["heading"]), np.array(m["steering"]), sc.vehicle)
            x[i, r] = [rear[0], rear[1], m["heading"], m["steering"]]
            u[i, r] = [m["speed"], m["steer_rate"]]
            q[i, r], est[i, r] = qq, m["estimate"]
            gamma[i, r], z[i, r] = m["gamma"], m["z"]
            reported[i, r] = True
            moving[i, r] = m["mode"] == "tracking"
            zeta[i] = m["zeta"]
        rows = np.nonzero(reported[:, r])[0]
        if len(rows):
            # from its first telemetry, warm-up included: a robot that skipped the mission's first ticks under
            # load was running all the same, and its edges are in its neighbours' estimates
            first = 0 if min(m["k"] for m in tel[rid]) < k0 else rows[0]
            running[first:rows[-1] + 1, r] = True
        # ground truth: the vehicle's own state stream, where there is one
        for m in log.messages.get(keys.state(rid), []):
            k = int(round(m["t"] / dt))
            if k < k0 or k > k1 or (k - k0) % every:
                continue
            i = (k - k0) // every
            x[i, r] = [m["x"], m["y"], m["heading"], m["steering"]]
            q[i, r] = output(x[i, r], sc.vehicle)
    disabled_at = {rid: np.inf for rid in ids}
    for e in log.messages.get(keys.events, []):
        if e["kind"] == "disable":
            disabled_at[e["detail"]["robot"]] = min(disabled_at[e["detail"]["robot"]], e["t"])
    t = grid * dt
    # ticks a running robot did not report: hold its last sample for the shape and the plots; gamma and z
    # stay missing so the invariant is judged on complete ticks only
    for i in range(1, T):
        for arr in (x, u, q, est):
            gap = running[i] & np.isnan(arr[i]).any(axis=-1)
            arr[i, gap] = arr[i - 1, gap]
    alive = running & (t[:, None] < np.array([disabled_at[rid] for rid in ids])[None, :] - 1e-9)
    for i in range(1, T):
        if np.isnan(zeta[i]).any():
            zeta[i] = zeta[i - 1]
    s = Series(ids=ids, t=t, x=x, u=u, q=q, estimate=est, gamma=gamma, z=z, alive=alive, running=running,
               moving=moving, zeta=zeta, meta={"source": str(path)})
    facts["missing_telemetry"] = int((running & ~reported).sum())
    return s, facts

