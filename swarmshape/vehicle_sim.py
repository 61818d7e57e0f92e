"""Simulated vehicles driven by their agents' commands: one rule for the world and for an agent's own vehicle.

A simulated vehicle drives as a real one does: its latest command is held (a zero-order hold), clipped to the
actuator limits, and integrated; a command older than ``CMD_TIMEOUT_S``, a stop, or a failed (disabled) robot
leaves it standing. The world integrates every vehicle it simulates at once (:func:`held_inputs`, then
:func:`drive`); with ``[vehicle] simulated_by = "agent"`` each agent integrates its own (:class:`OnboardVehicle`),
so that a robot's state and commands never cross a network, as on a real robot (docs/scenario.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from .core import scalar
from .core.safety import HOLD_TICKS
from .core.vehicle import VehicleParams, integrate, saturate

if TYPE_CHECKING:
    from .scenario import Scenario

CMD_TIMEOUT_S = 0.25  # a vehicle whose latest command is older than this stops


def command_hold_s(sc: Scenario) -> float:
    """How long a vehicle drives on its latest command, from the tick it was judged for: CMD_TIMEOUT_S, or with the
    safety filter on core.safety.HOLD_TICKS control ticks if that is shorter (the filter vouches for that long)."""
    return min(CMD_TIMEOUT_S, HOLD_TICKS / sc.rate_hz) if sc.safety.enabled else CMD_TIMEOUT_S
PHYSICS_PER_TICK = 2  # integration steps per control tick, by default (the world's --physics-hz: 2 x control rate)

Command = tuple[dict, float]  # a decoded command message and the mission time it came
LOCKSTEP_NEEDS_WORLD = ("--lockstep: the world integrates every vehicle tick by tick; set [vehicle] simulated_by = "
                        "\"world\" (or leave it out)")


def state_body(x: np.ndarray, speed: float, source: str) -> dict:
    """The body of a simulated vehicle's state message (``source``: who integrated it, "world" or "agent")."""
    return {"x": float(x[0]), "y": float(x[1]), "heading": float(x[2]), "steering": float(x[3]),
            "speed": speed, "source": source}


def held_input(c: Command | None, t: float, timeout_s: float, standing: bool) -> tuple[tuple[float, float], bool]:
    """The input (speed, steering rate) one vehicle holds at mission time ``t``: its latest command while fresh and
    not a stop; zero where it has none, where that is stale, or where ``standing`` (a failed robot stands where
    it stopped). Returns the input and whether the command was stale."""
    if standing or c is None:
        return (0.0, 0.0), False
    if t - c[1] > timeout_s:
        return (0.0, 0.0), True
    return ((0.0, 0.0) if c[0]["stop"] else (c[0]["speed"], c[0]["steer_rate"])), False


def held_inputs(commands: Sequence[Command | None], t: float, timeout_s: float,
                standing: Sequence[bool]) -> tuple[np.ndarray, int]:
    """:func:`held_input` of every vehicle: the inputs, shape (n, 2), and how many commands were stale."""
    u = np.zeros((len(commands), 2))
    stale = 0
    for n, (c, still) in enumerate(zip(commands, standing, strict=True)):
        u[n], was_stale = held_input(c, t, timeout_s, still)
        stale += was_stale
    return u, stale


def drive(x: np.ndarray, u: np.ndarray, dt: float, params: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """One physics step of length ``dt``: ``u`` clipped to the limits, then integrated. Returns (x, speeds)."""
    u, _ = saturate(u, x, dt, params)
    return integrate(x, u, dt, params), u[..., 0]


class OnboardVehicle:
    """An agent's own simulated vehicle, integrated in the agent's loop: at each tick it is advanced to the tick's
    mission time on the command it holds, then given the tick's command. A loop that skipped ticks finds it where
    it drove meanwhile (the held command, then standing once that went stale), as the world's would be. In plain
    floats (core.scalar), one vehicle being what an agent integrates: the same steps as :func:`held_input` and
    :func:`drive` (tests/test_vehicle_sim.py holds them equal)."""

    def __init__(self, state: Sequence[float], params: VehicleParams, tick_s: float,
                 timeout_s: float = CMD_TIMEOUT_S, steps_per_tick: int = PHYSICS_PER_TICK):
        self.x = (float(state[0]), float(state[1]), float(state[2]), float(state[3]))
        self.params, self.timeout_s = params, timeout_s
        self.step_s = tick_s / steps_per_tick
        self.t: float | None = None  # mission time the state is at; None until the first tick
        self.speed = 0.0
        self.stale_commands = 0
        self._cmd: Command | None = None

    def advance(self, t: float, disabled: bool) -> tuple[float, float, float, float]:
        """The state at mission time ``t`` (never back in time), driven there on the held command."""
        if self.t is None:
            self.t = t
        while self.t < t - 1e-9:
            u, stale = held_input(self._cmd, self.t, self.timeout_s, disabled)
            if stale:
                self.stale_commands += 1
                self._cmd = None  # counted once; it stands from here on
            if u == (0.0, 0.0):  # standing: no input moves it, whatever the time
                self.speed, self.t = 0.0, t
                break
            h = min(self.step_s, t - self.t)
            u, _ = scalar.saturate(u, self.x, h, self.params)
            self.x, self.speed, self.t = scalar.integrate(self.x, u, h, self.params), u[0], self.t + h
        return self.x

    def command(self, cmd: dict, t: float) -> None:
        self._cmd = (cmd, t)

    def state(self) -> dict:
        """The body of its state message."""
        return state_body(self.x, self.speed, "agent")


def carried_on(x: Sequence[float], t_state: float, t: float, sent: Sequence[tuple[float, dict]],
               params: VehicleParams, tick_s: float, hold_s: float) -> tuple[float, float, float, float]:
    """A simulated vehicle's state of mission time ``t_state`` driven on to ``t`` by the commands ``sent`` (its
    agent's, (time, command) oldest first), as the world drives it: the command in force at ``t_state``, then each
    one from its time. Exact when the world took each command at the tick it was sent for."""
    car = OnboardVehicle(x, params, tick_s, hold_s)
    car.advance(t_state, disabled=False)
    for at, cmd in sent:
        if at >= t - 1e-9:
            break
        if at > t_state + 1e-9:
            car.advance(at, disabled=False)
        car.command(cmd, at)
    return car.advance(t, disabled=False)
