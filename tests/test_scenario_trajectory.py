"""Scenario files and trajectories: the paper's defaults, clear errors, analytic derivatives."""

import numpy as np
import pytest

from swarmshape.scenario import PAPER_TOML, ScenarioError, dump_toml, from_dict, load, paper
from swarmshape.trajectory import TRAJECTORIES, Circle, Hold, Line, TrajectoryError, Waypoints, WindingRoad
from swarmshape.trajectory import from_dict as trajectory_from_dict


def test_paper_scenario_is_the_spec():
    sc = paper()
    assert sc.ids == list(range(1, 10))
    assert len(sc.edges) == 12 and (2, 5) in sc.edges and (5, 8) in sc.edges
    assert sc.kbar == (2.5, 2.5, 3.0, 0.06, 0.08) and sc.kchk == 0.0008
    assert sc.estimator.rho == 79 and sc.estimator.c == 2
    assert sc.vehicle.lookahead == 0.05 and sc.vehicle.wheelbase == 0.2
    assert [(f.kind, f.at, f.robot) for f in sc.faults] == [("disable", 20.0, 2)]
    zeta, rate = sc.trajectory.evaluate(np.array([0.0, 7.3]))
    t = 7.3
    np.testing.assert_allclose(zeta[1], [t + 4, 10 * np.sin(0.2 * t), np.arctan(2 * np.cos(0.2 * t)), 10.513, 13.57])
    th_dot = -0.4 * np.sin(0.2 * t) / (4 * np.cos(0.2 * t) ** 2 + 1)
    np.testing.assert_allclose(rate[1], [1, 2 * np.cos(0.2 * t), th_dot, 0, 0])


@pytest.mark.parametrize("traj", [
    WindingRoad(),
    WindingRoad(start=3.0, speed=2.0, amplitude=5.0),
    Hold(shape=(1.0, 2.0, 0.3, 2.0, 5.0)),
    Line(origin=(1.0, -2.0), heading=0.7, speed=1.5),
    Circle(radius=12.0, speed=-2.0),
    Waypoints(points=[[0, 0], [10, 0], [20, 10], [20, 30]], speed=1.5, s2=[2.0, 3.0, 3.0, 1.0], s1=6.0),
], ids=lambda t: t.kind)
def test_trajectory_rates_are_the_derivative_of_the_trajectory(traj):
    t = np.linspace(traj.start + 0.3, traj.start + 25.0, 60)
    h = 1e-5
    zp, _ = traj.evaluate(t + h)
    zm, _ = traj.evaluate(t - h)
    d = zp - zm
    d[:, 2] = np.mod(d[:, 2] + np.pi / 2, np.pi) - np.pi / 2  # orientation is an axis
    _, rate = traj.evaluate(t)
    np.testing.assert_allclose(rate, d / (2 * h), atol=2e-4)


def test_trajectory_holds_before_its_start_and_round_trips():
    traj = Line(start=5.0, speed=2.0)
    zeta, rate = traj.evaluate(np.array([0.0, 5.0]))
    np.testing.assert_allclose(zeta[0], zeta[1])
    assert np.all(rate[0] == 0)
    for cls in TRAJECTORIES.values():
        t = cls()
        back = trajectory_from_dict(t.to_dict())
        np.testing.assert_allclose(back.evaluate(3.0)[0], t.evaluate(3.0)[0])


def test_waypoints_move_at_the_given_speed_along_the_tangent():
    wp = Waypoints(points=[[0, 0], [10, 5], [20, 0]], speed=2.0)
    zeta, rate = wp.evaluate(np.linspace(0.5, wp.length / 2.0 - 0.5, 20))
    np.testing.assert_allclose(np.linalg.norm(rate[:, :2], axis=1), 2.0, rtol=2e-3)
    np.testing.assert_allclose(np.arctan2(rate[:, 1], rate[:, 0]), zeta[:, 2], atol=1e-6)
    end, end_rate = wp.evaluate(wp.length / 2.0 + 10)
    np.testing.assert_allclose(end[:2], [20, 0], atol=1e-6)
    assert np.all(end_rate == 0)


@pytest.mark.parametrize("change, message", [
    ({"rates": {"control_hz": "fast"}}, "rates.control_hz: expected a finite number"),
    ({"gains": {"kbar": [1, 2, 3]}}, "gains.kbar: expected a list of 5"),
    ({"graph": {"edges": [[1, 2], [2, 42]]}}, "graph.edges[1]: robot 42 is not in [[robots]]"),
    ({"graph": {"edges": [[1, 2]]}}, "graph: not connected"),
    ({"estimator": {"beta": 3.0}}, "estimator.beta: must be <= 1.0"),
    ({"vehicle": {"max_steering_rad": 1.6}}, "vehicle.max_steering_rad must be in (0, pi/2)"),
    ({"trajectory": {"kind": "spiral"}}, "trajectory.kind = 'spiral'"),
    ({"trajectory": {"kind": "line", "sped": 2}}, "unknown key(s) ['sped']"),
    ({"faults": [{"kind": "disable", "at": 5.0, "robot": 77}]}, "faults[0].robot: robot 77"),
    ({"faults": [{"kind": "explode", "at": 5.0}]}, "faults[0].kind = 'explode'"),
    ({"colour": "red"}, "scenario: unknown key(s) ['colour']"),
    ({"metrics": {"window_start_s": 90.0}}, "must be below duration_s"),
    ({"name": "has space"}, "name: 'has space'"),
])
def test_bad_scenarios_name_the_key_and_the_problem(change, message):
    import tomllib

    d = tomllib.loads(PAPER_TOML)
    d.update(change)
    with pytest.raises(ScenarioError) as err:
        from_dict(d)
    assert message in str(err.value)


def test_scenario_files_load_with_clear_errors(tmp_path):
    with pytest.raises(ScenarioError, match="does not exist"):
        load(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [unclosed")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load(bad)
    import tomllib

    good = tmp_path / "good.toml"
    good.write_text(dump_toml(tomllib.loads(PAPER_TOML)))
    assert load(good).edges == paper().edges


def test_generated_layouts_and_graphs():
    sc = from_dict({"layout": {"kind": "grid", "count": 16, "spacing": 2.0}, "graph": {"kind": "grid"}})
    assert len(sc.robots) == 16 and len(sc.edges) == 24
    ring = from_dict({"layout": {"kind": "grid", "count": 5}, "graph": {"kind": "ring"}})
    assert len(ring.edges) == 5
    rgg = from_dict({"layout": {"kind": "random", "count": 60, "seed": 3, "area": 12.0},
                     "graph": {"kind": "random_geometric", "radius": 3.5}})
    assert all(np.hypot(*np.subtract(rgg.robot(i).state[:2], rgg.robot(j).state[:2])) <= 3.5 for i, j in rgg.edges)


def test_trajectory_errors_are_clear():
    with pytest.raises(TrajectoryError, match="at least two"):
        Waypoints(points=[[0, 0]])
    with pytest.raises(TrajectoryError, match="s2 must be a positive number or one per waypoint"):
        Waypoints(points=[[0, 0], [1, 1]], s2=[1.0, 2.0, 3.0])
