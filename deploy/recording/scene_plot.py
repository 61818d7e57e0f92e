"""``swarm scene-plot``: draw one instant of a run's recorded scene, top-down, with matplotlib.

It reads what Foxglove would read: the ``/scene/*`` channels of the MCAP, decoded with the protobuf
schemas stored in the file itself (:func:`decoder`, no generated code), and draws every entity's
primitives (lines, cubes, arrows, spheres, texts) in the ``swarm`` frame. So the picture shows what
the 3D panel shows, and a wrong scene message shows up here too.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

SCENE_UPDATE_TOPICS = ("/scene/graph", "/scene/trails", "/scene/estimates", "/scene/shapes", "/scene/robots")


END_MARGIN_S = 0.5  # the default instant, before the mission's end (plot_scene)

def decoder(schema_name: str, schema_data: bytes) -> Callable[[bytes], Any]:
    """A decoder for protobuf messages of ``schema_name``, from a serialized FileDescriptorSet."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    pending = {fd.name: fd for fd in fds.file}
    while pending:  # add each file after the files it imports
        ready = [fd for fd in pending.values() if all(d not in pending for d in fd.dependency)]
        if not ready:
            raise ValueError(f"schema {schema_name}: unresolved imports in {sorted(pending)}")
        for fd in ready:
            pool.Add(fd)
            del pending[fd.name]
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
    return cls.FromString


def read_scene(path: str | os.PathLike[str], topics: tuple[str, ...] = SCENE_UPDATE_TOPICS
               ) -> dict[str, list[tuple[int, Any]]]:
    """Every message on ``topics`` as ``(log_time_ns, decoded)``, decoded with the file's own schemas."""
    out: dict[str, list[tuple[int, Any]]] = {t: [] for t in topics}
    decoders: dict[int, Callable[[bytes], Any]] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=list(topics)):
            if channel.message_encoding != "protobuf" or schema is None or schema.encoding != "protobuf":
                raise ValueError(f"{channel.topic}: expected protobuf, got {channel.message_encoding}")
            if schema.id not in decoders:
                decoders[schema.id] = decoder(schema.name, schema.data)
            out[channel.topic].append((message.log_time, decoders[schema.id](message.data)))
    return out


def _yaw(pose: Any) -> float:
    q = pose.orientation
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))


def _rgba(c: Any) -> tuple[float, float, float, float]:
    return (c.r, c.g, c.b, c.a)


def draw_entities(ax: Any, entities: list[Any]) -> None:
    """Draw SceneEntity primitives top-down (x east, y north); z only orders nothing, it is dropped."""
    from matplotlib.patches import Circle, Polygon

    for e in entities:
        for ln in e.lines:
            xs, ys = [p.x for p in ln.points], [p.y for p in ln.points]
            if ln.type == 2:  # LINE_LIST: pairs
                for i in range(0, len(xs) - 1, 2):
                    c = _rgba(ln.colors[i]) if ln.colors else _rgba(ln.color)
                    ax.plot(xs[i:i + 2], ys[i:i + 2], color=c, lw=1.6, zorder=1)
            elif xs:
                ax.plot(xs, ys, color=_rgba(ln.color), lw=max(0.6, ln.thickness * 30), zorder=2)
        for cube in e.cubes:
            h, cx, cy = _yaw(cube.pose), cube.pose.position.x, cube.pose.position.y
            hx, hy = cube.size.x / 2, cube.size.y / 2
            corners = [(cx + a * math.cos(h) - b * math.sin(h), cy + a * math.sin(h) + b * math.cos(h))
                       for a, b in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))]
            ax.add_patch(Polygon(corners, closed=True, color=_rgba(cube.color), zorder=4))
        for arrow in e.arrows:
            h, ax0, ay0 = _yaw(arrow.pose), arrow.pose.position.x, arrow.pose.position.y
            length = arrow.shaft_length + arrow.head_length
            ax.annotate("", xy=(ax0 + length * math.cos(h), ay0 + length * math.sin(h)), xytext=(ax0, ay0),
                        arrowprops={"arrowstyle": "-|>", "color": _rgba(arrow.color), "lw": 1.5}, zorder=5)
        for sphere in e.spheres:
            ax.add_patch(Circle((sphere.pose.position.x, sphere.pose.position.y), sphere.size.x / 2,
                                color=_rgba(sphere.color), zorder=3 if sphere.color.a < 1 else 6))
        for text in e.texts:
            c = _rgba(text.color)
            ax.text(text.pose.position.x, text.pose.position.y + 0.35, text.text, ha="center", va="bottom",
                    fontsize=8, color=c if c[:3] != (1.0, 1.0, 1.0) else (0.1, 0.1, 0.1), zorder=7)


def latest_before(msgs: list[tuple[int, Any]], t_ns: int) -> Any | None:
    """The last message logged at or before ``t_ns`` (the state Foxglove shows at that time)."""
    best = None
    for lt, m in msgs:
        if lt <= t_ns:
            best = m
    return best


def plot_scene(path: str | os.PathLike[str], out: str | os.PathLike[str], at: float | None = None,
               title: str | None = None) -> dict[str, int]:
    """Draw the scene at mission time ``at`` (default: END_MARGIN_S before the end); returns entity counts per
    topic."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from .mcap_log import read_messages

    scene = read_scene(path)
    metrics = [(lt, m) for topic, lt, m in read_messages(path) if topic == "/scene/metrics"]
    if not metrics or not scene["/scene/robots"]:
        raise ValueError(f"{path}: no scene recorded (was it written with --no-scene?)")
    if at is None:  # the end of the mission, less a margin: as the mission ends the agents stop, and the scene
        at = max(m["t"] for _, m in metrics) - END_MARGIN_S  # shows them lost from the frame that saw them go
    t_ns, m_at = next(((lt, m) for lt, m in metrics if m["t"] >= at), metrics[-1])
    t_mission = m_at["t"]
    fig, ax = plt.subplots(figsize=(9, 6.5))
    counts = {}
    for topic in SCENE_UPDATE_TOPICS:
        update = latest_before(scene[topic], t_ns)
        entities = list(update.entities) if update is not None else []
        counts[topic] = len(entities)
        draw_entities(ax, entities)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    from swarmshape.deploy.viewing.scene import (
        DESIRED_COLOUR,
        ESTIMATE_COLOUR,
        LINK_COLOURS,
        STATUS_COLOURS,
        TRUE_COLOUR,
    )

    legend = [Line2D([], [], color=TRUE_COLOUR, lw=2, label="true shape"),
              Line2D([], [], color=DESIRED_COLOUR, lw=2, label="desired shape ζ(t)"),
              Line2D([], [], color=ESTIMATE_COLOUR, lw=1, alpha=0.6, label="robots' estimates"),
              Line2D([], [], color=LINK_COLOURS["two_way"], lw=1.5, label="link: two-way"),
              Line2D([], [], color=LINK_COLOURS["down"], lw=1.5, alpha=0.5, label="link: down"),
              Line2D([], [], color=STATUS_COLOURS["tracking"], marker="s", ls="", label="robot tracking"),
              Line2D([], [], color=STATUS_COLOURS["failed"], marker="s", ls="", label="robot failed")]
    ax.legend(handles=legend, loc="upper left", fontsize=8, framealpha=0.85)
    ax.set_title(title or f"{Path(path).name}: the recorded scene at t = {t_mission:.1f} s "
                          "(drawn from /scene/* by swarm scene-plot)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return counts


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("scene-plot", help="draw a run's recorded Foxglove scene at one instant (PNG)",
                              description="Decode the /scene/* channels of a run's MCAP with the schemas in the "
                                          "file and draw the scene at one mission time, top-down.")
    p.add_argument("log", type=Path, help="the run's swarm.mcap")
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.add_argument("--at", type=float, default=None, metavar="T",
                   help=f"mission time (default: {END_MARGIN_S:g} s before the end)")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    if not args.log.exists():
        raise FileNotFoundError(f"no such log: {args.log}")
    counts = plot_scene(args.log, args.out, args.at)
    print(f"wrote {args.out}: " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    return 0
