"""The paper's figures, drawn from a :class:`~swarmshape.metrics.Series` (any run, sim or networked)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .core.shape import shape_curve, shape_error  # noqa: E402
from .metrics import Series  # noqa: E402


def _robot_lines(ax, t, values, ids, alive, label_fmt="robot {}"):
    for k, rid in enumerate(ids):
        v = np.where(alive[:, k], values[:, k], np.nan)
        ax.plot(t, v, lw=0.9, label=label_fmt.format(rid))


def _events(ax, events):
    for at, text in events:
        ax.axvline(at, color="0.4", ls=":", lw=1)
        ax.text(at, 1.0, f" {text}", transform=ax.get_xaxis_transform(), fontsize=7, va="top", color="0.3")


def plot_all(s: Series, out: Path, title: str = "", events: list[tuple[float, str]] | None = None,
             coverage: float = 0.9) -> list[Path]:
    """Write fig1..fig5 PNGs into ``out``; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    events = events or []
    a = s.true_shape()
    paths = []
    present = s.running

    # Fig. 1b: paths, tracks and shape snapshots along the road
    fig, ax = plt.subplots(figsize=(11, 5))
    ax.plot(s.zeta[:, 0], s.zeta[:, 1], "k--", lw=1, label="desired centre")
    for k, rid in enumerate(s.ids):
        m = s.alive[:, k]
        ax.plot(np.where(m, s.q[:, k, 0], np.nan), np.where(m, s.q[:, k, 1], np.nan), lw=0.8, label=f"robot {rid}")
        dead = np.where(present[:, k] & ~s.alive[:, k])[0]
        if len(dead):
            ax.plot(s.q[dead, k, 0], s.q[dead, k, 1], "x", color="red", ms=8)
    snaps = np.linspace(0, len(s.t) - 1, 9).astype(int)
    for n, k in enumerate(snaps):
        if np.all(np.isfinite(a[k])):
            c = shape_curve(a[k], p=coverage)
            ax.plot(c[:, 0], c[:, 1], color="tab:red", lw=1.2, alpha=0.8, label="abstract shape" if n == 0 else None)
            d = shape_curve(s.zeta[k], p=coverage)
            ax.plot(d[:, 0], d[:, 1], color="0.5", lw=0.8, ls=":", label="desired shape" if n == 0 else None)
            alive = s.alive[k]
            ax.plot(s.q[k, alive, 0], s.q[k, alive, 1], "k.", ms=4)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{title}: swarm path, robot tracks and shape (p = {coverage:g})")
    ax.legend(fontsize=6, ncol=2, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    paths.append(out / "fig1_paths.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    # Fig. 2a-d: centre, orientation, width and length against the desired values
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    panels = [((0, 1), "centre (m)", ("mu_x", "mu_y")), ((2,), "orientation theta (rad)", ("theta",)),
              ((3,), "width parameter s2 (m^2)", ("s2",)), ((4,), "length parameter s1 (m^2)", ("s1",))]
    for ax, (cols, label, names) in zip(axes.ravel(), panels, strict=True):
        for c, name in zip(cols, names, strict=True):
            ax.plot(s.t, a[:, c], lw=1.5, label=f"{name}")
            ax.plot(s.t, s.zeta[:, c], "k--", lw=1, label=f"{name} desired")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        _events(ax, events)
    for ax in axes[1]:
        ax.set_xlabel("mission time (s)")
    fig.suptitle(f"{title}: abstract shape against the desired trajectory")
    fig.tight_layout()
    paths.append(out / "fig2_shape.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    # Fig. 3 and 4: inputs, heading and steering
    for name, cols, labels in (("fig3_inputs.png", ((s.u, 0), (s.u, 1)), ("speed v (m/s)", "steering rate (rad/s)")),
                               ("fig4_angles.png", ((s.x, 2), (s.x, 3)), ("heading (rad)", "steering angle (rad)"))):
        fig, axes = plt.subplots(2, 1, figsize=(11, 6), sharex=True)
        for ax, (arr, c), label in zip(axes, cols, labels, strict=True):
            values = arr[..., c]
            if c == 2 and arr is s.x:
                values = np.unwrap(values, axis=0)
            _robot_lines(ax, s.t, values, s.ids, present)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            _events(ax, events)
        axes[0].legend(fontsize=6, ncol=5)
        axes[1].set_xlabel("mission time (s)")
        fig.suptitle(f"{title}: {'inputs' if 'inputs' in name else 'heading and steering'} of every robot")
        fig.tight_layout()
        paths.append(out / name)
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)

    # estimation error of every robot
    err = shape_error(s.estimate, a[:, None, :])
    rows = ((np.linalg.norm(err[..., :2], axis=-1), "centre error |mu_i - mu| (m)"),
            (np.abs(err[..., 2]), "orientation error (rad)"),
            (np.max(np.abs(err[..., 3:]), axis=-1), "spread error max |s_i - s| (m^2)"))
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    for ax, (e, label) in zip(axes, rows, strict=True):
        _robot_lines(ax, s.t, np.maximum(e, 1e-9), s.ids, s.alive)
        ax.set_yscale("log")
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3, which="both")
        _events(ax, events)
    axes[0].legend(fontsize=6, ncol=5)
    axes[-1].set_xlabel("mission time (s)")
    fig.suptitle(f"{title}: each robot's estimation error against the true shape")
    fig.tight_layout()
    paths.append(out / "fig5_estimation_error.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


def fault_events(scenario) -> list[tuple[float, str]]:
    out = []
    for f in scenario.faults:
        what = {"disable": f"robot {f.robot} fails", "cut": f"link {f.link} cut", "restore": f"link {f.link} back",
                "loss": f"loss {f.loss}"}[f.kind]
        out.append((f.at, what))
    for r in scenario.robots:
        if r.join_at is not None:
            out.append((r.join_at, f"robot {r.id} joins"))
    return out
