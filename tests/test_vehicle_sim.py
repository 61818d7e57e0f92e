"""The simulated vehicle's rule (swarmshape/vehicle_sim.py), as the world and an agent's own vehicle apply it."""

import tomllib

import numpy as np
import pytest

from swarmshape.core.vehicle import VehicleParams, integrate
from swarmshape.protocol import Keys
from swarmshape.scenario import PAPER_TOML, ScenarioError, from_dict
from swarmshape.security import grants
from swarmshape.vehicle_sim import CMD_TIMEOUT_S, OnboardVehicle, carried_on, drive, held_inputs

P = VehicleParams()
TICK = 0.02


def cmd(speed=1.0, steer_rate=0.0, stop=False):
    return {"speed": speed, "steer_rate": steer_rate, "stop": stop}


def test_held_inputs_move_only_on_a_fresh_command_that_is_no_stop():
    commands = [(cmd(1.0, 0.5), 0.0), (cmd(1.0), -1.0), (cmd(stop=True), 0.0), None, (cmd(2.0), 0.0)]
    u, stale = held_inputs(commands, 0.1, CMD_TIMEOUT_S, [False, False, False, False, True])
    assert u.tolist() == [[1.0, 0.5], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]
    assert stale == 1  # the second: 1.1 s old; the disabled fifth stands without counting


def test_onboard_vehicle_drives_the_held_command_in_the_worlds_steps():
    v = OnboardVehicle([0.0, 0.0, 0.0, 0.0], P, TICK)
    assert v.advance(0.0, disabled=False) == (0.0, 0.0, 0.0, 0.0)
    v.command(cmd(1.0, 0.5), 0.0)
    x = v.advance(TICK, disabled=False)
    expected = np.zeros(4)
    for _ in range(2):  # two physics steps per tick, as the world's default --physics-hz
        expected = integrate(expected, np.array([1.0, 0.5]), TICK / 2, P)
    assert np.allclose(x, expected, rtol=0.0, atol=1e-12) and v.speed == 1.0
    assert v.state()["source"] == "agent" and v.state()["x"] == pytest.approx(expected[0])


@pytest.mark.parametrize("seed", range(5))
def test_onboard_vehicle_in_floats_is_the_worlds_rule(seed):
    """The agent's own vehicle (plain floats) and the world's (held_inputs, then drive, on arrays) step alike:
    random commands beyond the limits, stops, and commands that go stale between ticks."""
    rng = np.random.default_rng(seed)
    x0 = [rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-3, 3), rng.uniform(-1.1, 1.1)]
    hold = 3 * TICK
    v = OnboardVehicle(x0, P, TICK, hold)
    v.advance(0.0, disabled=False)  # its clock starts at its first tick
    world_x, latest = np.array([x0]), None
    t = 0.0
    for k in range(60):
        t_next = t + TICK * (1 if rng.random() < 0.8 else int(rng.integers(2, 6)))  # some ticks skipped
        if rng.random() < 0.9:
            c = cmd(stop=True) if rng.random() < 0.1 else cmd(rng.uniform(-7, 7), rng.uniform(-8, 8))
            v.command(c, t)
            latest = (c, t)
        got = v.advance(t_next, disabled=False)
        while t < t_next - 1e-9:  # the world's physics steps between the two ticks
            u, _ = held_inputs([latest], t, hold, [False])
            world_x, _ = drive(world_x, u, TICK / 2, P)
            t += TICK / 2
        t = t_next
        assert np.allclose(got, world_x[0], rtol=0.0, atol=1e-12), (k, got, world_x[0])


def test_onboard_vehicle_after_skipped_ticks_drove_until_its_command_went_stale_then_stood():
    v = OnboardVehicle([0.0, 0.0, 0.0, 0.0], P, TICK)
    v.advance(0.0, disabled=False)
    v.command(cmd(1.0), 0.0)
    x = v.advance(2.0, disabled=False)  # the loop stalled for 2 s
    assert x[0] == pytest.approx(CMD_TIMEOUT_S, abs=TICK / 2)  # 1 m/s for the timeout, then a stop
    assert v.speed == 0.0 and v.stale_commands == 1
    assert v.advance(3.0, disabled=False)[0] == x[0] and v.stale_commands == 1  # standing: counted once
    assert v.advance(1.0, disabled=False)[0] == x[0]  # never back in time


def test_a_disabled_onboard_vehicle_stands_where_it_stopped():
    v = OnboardVehicle([1.0, 2.0, 0.3, 0.1], P, TICK)
    v.advance(0.0, disabled=False)
    v.command(cmd(1.0, 1.0), 0.0)
    assert v.advance(0.5, disabled=True) == (1.0, 2.0, 0.3, 0.1) and v.speed == 0.0


def paper(simulated_by):
    d = tomllib.loads(PAPER_TOML)
    d["vehicle"]["simulated_by"] = simulated_by
    return from_dict(d)


def test_simulated_by_decides_who_integrates_and_who_may_send_the_state():
    world, onboard = paper("world"), paper("agent")
    assert world.world_vehicles == world.simulated == onboard.simulated == list(range(1, 10))
    assert onboard.world_vehicles == [] and onboard.simulates_onboard(3) and not world.simulates_onboard(3)
    state = Keys("paper").state(3)
    assert state in grants(onboard, "agent-3").put and state not in grants(onboard, "agent-3").sub
    assert state not in grants(onboard, "world").put and state in grants(world, "world").put
    with pytest.raises(ScenarioError, match=r"vehicle.simulated_by: 'robot' must be one of \['world', 'agent'\]"):
        paper("robot")


def test_a_lock_step_run_refuses_vehicles_simulated_by_their_agents():
    from swarmshape.world.process import check_lockstep

    check_lockstep(paper("world"))
    with pytest.raises(ValueError, match=r'simulated_by = "world"'):
        check_lockstep(paper("agent"))


@pytest.mark.parametrize("late_ticks", [1, 2, 3])
def test_a_late_state_carried_on_by_the_commands_sent_since_is_the_vehicles_state_at_the_tick(late_ticks):
    """An agent that wakes on tick k before the world's state of tick k came has the state of tick k - late:
    carried on by the commands it sent since (one of them a stop), it is the state the vehicle has at tick k."""
    rng = np.random.default_rng(late_ticks)
    hold = 3 * TICK
    vehicle = OnboardVehicle([1.0, 2.0, 0.3, 0.1], P, TICK, hold)
    states, sent = {}, []
    for k in range(12):
        states[k] = tuple(vehicle.advance(k * TICK, disabled=False))
        c = cmd(stop=True) if k == 9 else cmd(rng.uniform(-1.0, 2.0), rng.uniform(-3.0, 3.0))
        vehicle.command(c, k * TICK)
        sent.append((k * TICK, c))
    k = 11
    got = carried_on(states[k - late_ticks], (k - late_ticks) * TICK, k * TICK, sent[-8:], P, TICK, hold)
    assert np.allclose(got, states[k], rtol=0.0, atol=1e-12), (got, states[k])
    assert not np.allclose(states[k - late_ticks], states[k], atol=1e-3)  # it did drive on meanwhile


def test_the_world_holds_a_command_from_the_tick_it_was_judged_for_not_from_when_it_came():
    """A loop that falls behind the world sends commands of ticks gone by. The safety filter judged each on the
    state of its tick, for at most HOLD_TICKS ticks (core.safety): the world drives one only for what remains of
    that, and one older leaves the car standing. Held from when they came instead, commands of an overloaded swarm
    (`swarm run --speed 4` on two cores) were driven ticks after the state they were judged on, and robots ran into
    each other in each of three runs."""
    from zenoh_fakes import Sample

    from swarmshape import protocol
    from swarmshape.transport import ZenohOptions
    from swarmshape.world.process import World

    sc = from_dict({"name": "hold", "duration_s": 10.0, "metrics": {"window_start_s": 1.0},
                    "graph": {"edges": [[1, 2]]},
                    "robots": [{"id": i, "state": [2.0 * i, 0.0, 0.0, 0.0]} for i in (1, 2)]})
    world = World(sc, ZenohOptions())
    hold, dt = world.cmd_timeout_s, 1.0 / sc.rate_hz
    world.t = 5.0
    on_cmd = world._on_cmd(1)
    on_cmd(Sample(protocol.encode("cmd", {"id": 1, "t": 5.0 - 2 * dt, "seq": 1, "speed": 0.5, "steer_rate": 0.0,
                                          "stop": False})))  # two ticks late: one tick of its hold is left
    x0 = world.x[1].copy()
    world._integrate(dt / 2)
    assert world.x[1][0] > x0[0]  # driven
    world.t = 5.0 + hold - 2 * dt + dt / 2
    x1 = world.x[1].copy()
    world._integrate(dt / 2)
    assert (world.x[1] == x1).all() and world.stats.stale_commands == 1  # its hold ran out: standing
    world.t = 6.0
    on_cmd(Sample(protocol.encode("cmd", {"id": 1, "t": 6.0 - 4 * dt, "seq": 2, "speed": 0.5, "steer_rate": 0.0,
                                          "stop": False})))  # older than its hold when it came: never driven
    x2 = world.x[1].copy()
    world._integrate(dt / 2)
    assert (world.x[1] == x2).all()
    on_cmd(Sample(protocol.encode("cmd", {"id": 1, "t": 6.5, "seq": 3, "speed": 0.5, "steer_rate": 0.0,
                                          "stop": False})))  # from a clock ahead of the world's: held from now
    assert world._cmd[1][1] == 6.0


def test_a_loop_behind_the_world_skips_the_ticks_whose_states_are_past():
    """The world's state of a later tick has come: the ticks before it are over (a command for one of them would
    reach the world with little of its hold left), so the loop skips to the state's tick, at most a few ticks
    ahead whatever a message says; a bridge's states (Unix time) and an agent's own vehicle are not judged so."""
    from zenoh_fakes import Sample

    from swarmshape import protocol
    from swarmshape.agent.process import CATCH_UP_TICKS, Agent
    from swarmshape.clock import SimClock, WallClock
    from swarmshape.transport import ZenohOptions

    sc = from_dict(tomllib.loads(PAPER_TOML))
    agent = Agent(sc, 3, ZenohOptions(), SimClock())
    assert agent._world_ahead(100) == 0  # no state yet

    def state(k: int, source: str = "world") -> None:
        agent._on_state(Sample(protocol.encode("state", {"t": k / sc.rate_hz, "seq": k, "id": 3, "x": 0.0, "y": 0.0,
                                                         "heading": 0.0, "steering": 0.0, "speed": 0.0,
                                                         "source": source})), k / sc.rate_hz)

    state(100)
    assert agent._world_ahead(100) == 0 and agent._world_ahead(101) == 0  # of this tick, or behind it
    state(102)
    assert agent._world_ahead(100) == 2
    state(200)
    assert agent._world_ahead(100) == CATCH_UP_TICKS + 1  # bounded
    onboard = Agent(paper("agent"), 3, ZenohOptions(), SimClock())
    assert onboard._world_ahead(0) == 0
    walled = Agent(sc, 3, ZenohOptions(), WallClock(0.0))  # the world's time is another clock's
    walled._state = agent._state
    assert walled._world_ahead(100) == 0
