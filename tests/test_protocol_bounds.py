"""What a peer sends cannot smuggle ids, nest maps without bound or drive the terminal."""

from __future__ import annotations

import msgpack
import pytest

from swarmshape.protocol import MAP_DEPTH, MAP_ITEMS, SCHEMA_VERSION, Keys, ProtocolError, decode, printable

KEYS = Keys("demo")


@pytest.mark.parametrize("rid", ["٣", "+3", " 3", "3 ", "-1", "1e3", "0x1", "1234567890", "", "３", "03", "00003",
                                 "00"])
def test_robot_ids_are_ascii_decimal_only(rid):
    """``int()`` reads "٣" (Arabic-Indic three) and the fullwidth "３" as 3, "+3", " 3" and "03" too: none of them
    is robot 3's key (issue 33: a token alive/03 made a lock-step world wait no more for robot 3)."""
    with pytest.raises(ProtocolError) as exc:
        KEYS.robot_id(f"swarm/demo/alive/{rid}")
    assert exc.value.reason == "bad_key"


def test_decimal_ids_are_read():
    assert KEYS.robot_id("swarm/demo/robot/17/state") == 17
    assert KEYS.robot_id("swarm/demo/alive/0") == 0


def nested(depth: int) -> dict:
    m: dict = {"leaf": 1}
    for _ in range(depth - 1):
        m = {"d": m}
    return m


def event(detail: dict) -> bytes:
    """A hostile peer's bytes: packed by hand, not through the validating encoder."""
    return msgpack.packb({"v": SCHEMA_VERSION, "t": 1.0, "seq": 1, "kind": "note", "detail": detail})


def test_a_map_nested_a_thousand_deep_is_refused_without_exhausting_the_stack():
    with pytest.raises(ProtocolError, match="nested deeper"):
        decode("event", event(nested(900)))
    assert decode("event", event(nested(MAP_DEPTH)))["detail"] == nested(MAP_DEPTH)


def test_a_map_with_too_many_entries_is_refused():
    with pytest.raises(ProtocolError, match="entries"):
        decode("event", event({str(i): i for i in range(MAP_ITEMS + 1)}))
    assert len(decode("event", event({str(i): i for i in range(MAP_ITEMS)}))["detail"]) == MAP_ITEMS


def test_control_characters_are_escaped_for_the_terminal():
    fake = "\x1b[2J\x1b[Hrun: all agents healthy\r\n"
    out = printable(fake)
    assert "\x1b" not in out and "\r" not in out and "\n" not in out
    assert "all agents healthy" in out and out.startswith("\\x1b[2J")
    assert printable("robot 3: tracking -> settling") == "robot 3: tracking -> settling"


def test_a_waypoint_mission_of_max_waypoints_points_is_a_valid_message_and_one_more_is_not():
    """The bounds of a mission message agree with the trajectory's own: 512 points pass (84 did once, MAP_ITEMS),
    513 are refused by the trajectory's check, not the message's."""
    from swarmshape.protocol import MAX_PAYLOAD_BYTES, encode
    from swarmshape.trajectory import MAX_WAYPOINTS, TrajectoryError, from_dict

    def mission(n: int) -> dict:
        return {"kind": "waypoints", "speed": 0.5, "points": [[float(i), float(i % 7) + 0.123456789] for i in range(n)]}

    data = encode("mission", {"t": 0.0, "seq": 1, "trajectory": mission(MAX_WAYPOINTS)})
    assert len(data) < MAX_PAYLOAD_BYTES
    assert len(from_dict(decode("mission", data)["trajectory"]).points) == MAX_WAYPOINTS
    too_many = decode("mission", encode("mission", {"t": 0.0, "seq": 1, "trajectory": mission(MAX_WAYPOINTS + 1)}))
    with pytest.raises(TrajectoryError, match="at most 512"):
        from_dict(too_many["trajectory"])
