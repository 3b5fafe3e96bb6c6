"""A PNG of what a recording shows in Foxglove's 3D panel, drawn from its scene messages.

Run: python -m deploy.mcap_picture FLIGHT.mcap OUT.png [--at S [S ...]]
Reads `/scene/obstacles` and `/scene/agents` (and `/scene/slots`) of a flight.mcap back with the
`mcap` reader and deploy.foxglove_wire (no protobuf library), and draws, in 3-D: the obstacles
(cubes, cylinders, spheres), each agent's track, and at each time of `--at` (default: a third,
two thirds and the end of the flight) every agent as a dot in the colour the file gives it
(its mode), its formation slot (a hollow square) and its velocity arrow. The picture is only as
true as the file: it decodes exactly what a viewer would.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Patch
from mcap.reader import make_reader
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from deploy.foxglove_scene import MODE_COLOURS, TOPICS
from deploy.foxglove_wire import colour, fields, scene_entities, vector3
from protocol.types import Mode

__all__ = ["draw", "main", "read_scene"]

Scene = dict[str, Any]


def _pose(prim: dict[int, list[Any]]) -> tuple[np.ndarray, float]:
    """Position and yaw of a primitive's pose (field 1)."""
    pose = fields(prim.get(1, [b""])[0])
    pos = np.array(vector3(pose.get(1, [b""])[0]))
    q = fields(pose.get(2, [b""])[0])
    qz, qw = q.get(3, [0.0])[0], q.get(4, [0.0])[0]
    return pos, 2.0 * math.atan2(qz, qw)


def read_scene(path: Path) -> Scene:
    """The agents' positions and colours per scene update, their slots, and the obstacles."""
    times: list[float] = []
    pos: list[list[np.ndarray]] = []
    rgba: list[list[tuple[float, float, float, float]]] = []
    vel_tip: list[list[np.ndarray]] = []
    slots: dict[float, list[np.ndarray]] = {}
    obstacles: list[tuple[str, np.ndarray, np.ndarray, float]] = []
    with path.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            t = message.log_time / 1e9
            if channel.topic == TOPICS["obstacles"] and not obstacles:
                for e in scene_entities(message.data):
                    for field, kind in ((8, "cube"), (10, "cylinder"), (9, "sphere")):
                        for raw in e.get(field, []):
                            prim = fields(raw)
                            centre, yaw = _pose(prim)
                            size = np.array(vector3(prim.get(2, [b""])[0]))
                            obstacles.append((kind, centre, size, yaw))
            elif channel.topic == TOPICS["agents"]:
                times.append(t)
                row_p, row_c, row_v = [], [], []
                for e in scene_entities(message.data):
                    sphere = fields(e[9][0])
                    p, _ = _pose(sphere)
                    row_p.append(p)
                    row_c.append(colour(sphere[3][0]))
                    if 7 in e:
                        arrow = fields(e[7][0])
                        a_pos, _ = _pose(arrow)
                        length = arrow.get(2, [0.0])[0] + arrow.get(4, [0.0])[0]
                        q = fields(fields(arrow[1][0]).get(2, [b""])[0])
                        qx, qy, qz, qw = (q.get(k, [0.0])[0] for k in (1, 2, 3, 4))
                        # the arrow's +x axis rotated by its quaternion
                        d = np.array(
                            [
                                1 - 2 * (qy * qy + qz * qz),
                                2 * (qx * qy + qw * qz),
                                2 * (qx * qz - qw * qy),
                            ]
                        )
                        row_v.append(a_pos + length * d)
                    else:
                        row_v.append(p)
                pos.append(row_p)
                rgba.append(row_c)
                vel_tip.append(row_v)
            elif channel.topic == TOPICS["slots"]:
                slots[t] = [
                    _pose(fields(e[8][0]))[0] for e in scene_entities(message.data) if 8 in e
                ]
    if not times:
        raise ValueError(f"{path}: no {TOPICS['agents']} scene")
    return {
        "t_s": np.array(times),
        "pos_m": np.array(pos),
        "rgba": rgba,
        "tip_m": np.array(vel_tip),
        "slots": slots,
        "obstacles": obstacles,
    }


def _box(ax: Any, centre: np.ndarray, size: np.ndarray, yaw: float, rgba: Any) -> None:
    c, s = math.cos(yaw), math.sin(yaw)
    half = size / 2.0
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * half
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    pts = corners @ rot.T + centre
    faces = [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]]
    ax.add_collection3d(
        Poly3DCollection([pts[f] for f in faces], facecolor=rgba, edgecolor=(0.3, 0.2, 0.1, 0.5))
    )


def _cylinder(ax: Any, centre: np.ndarray, size: np.ndarray, rgba: Any) -> None:
    th, z = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.array([-0.5, 0.5]) * size[2])
    r = size[0] / 2.0
    ax.plot_surface(
        centre[0] + r * np.cos(th), centre[1] + r * np.sin(th), centre[2] + z, color=rgba
    )


def draw(scene: Scene, out: Path, at_s: list[float] | None = None, title: str = "") -> Path:
    """Draw `scene` (read_scene) into `out`."""
    t, pos = scene["t_s"], scene["pos_m"]
    if at_s is None:
        at_s = [t[-1] / 3.0, 2.0 * t[-1] / 3.0, t[-1]]
    fig = plt.figure(figsize=(11, 6.5))
    ax = fig.add_subplot(projection="3d")
    for kind, centre, size, yaw in scene["obstacles"]:
        face = (0.6, 0.35, 0.25, 0.35)
        if kind == "cube":
            _box(ax, centre, size, yaw, face)
        elif kind == "cylinder":
            _cylinder(ax, centre, size, face)
        else:
            _box(ax, centre, size, 0.0, face)
    for i in range(pos.shape[1]):
        ax.plot(pos[:, i, 0], pos[:, i, 1], pos[:, i, 2], color=(0.5, 0.5, 0.5, 0.5), lw=0.7)
    slot_times = np.array(sorted(scene["slots"]))
    for when in at_s:
        k = int(np.argmin(np.abs(t - when)))
        p = pos[k]
        ax.scatter(
            p[:, 0], p[:, 1], p[:, 2], c=[c[:3] for c in scene["rgba"][k]], s=28, depthshade=False
        )
        tip = scene["tip_m"][k] - p
        ax.quiver(p[:, 0], p[:, 1], p[:, 2], tip[:, 0], tip[:, 1], tip[:, 2], color="k", lw=0.6)
        if len(slot_times):
            slots = np.array(scene["slots"][slot_times[np.argmin(np.abs(slot_times - t[k]))]])
            if len(slots):
                ax.scatter(
                    slots[:, 0],
                    slots[:, 1],
                    slots[:, 2],
                    marker="s",
                    s=90,
                    facecolors="none",
                    edgecolors=(0.2, 0.7, 0.3),
                )
        ax.text(*(p.mean(axis=0) + (0, 0, 6)), f"t = {t[k]:.0f} s", fontsize=8, ha="center")
    span = np.ptp(pos.reshape(-1, 3), axis=0)
    ax.set_box_aspect((max(span[0], 1), 1.6 * max(span[1], 1), 3 * max(span[2], 1)), zoom=1.35)
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.set_zlabel("z (m)")
    ax.view_init(elev=32, azim=-58)
    handles = [
        Patch(color=MODE_COLOURS[int(Mode.FORMATION)][:3], label="formation mode"),
        Patch(color=MODE_COLOURS[int(Mode.AVOIDANCE)][:3], label="avoidance mode"),
        Patch(facecolor="none", edgecolor=(0.2, 0.7, 0.3), label="the agent's own slot"),
        Patch(color=(0.6, 0.35, 0.25, 0.35), label="obstacle"),
    ]
    ax.legend(handles=handles, loc="upper left", fontsize=8)
    ax.set_title(title or "decoded from flight.mcap's scene messages", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("file", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--at", type=float, nargs="+", metavar="S", help="snapshot times, s")
    ap.add_argument("--title", default="")
    args = ap.parse_args(argv)
    draw(read_scene(args.file), args.out, args.at, args.title)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
