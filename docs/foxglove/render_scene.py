"""Render a run log's 3D scene messages with matplotlib (what ``docs/foxglove/scene.png`` is).

Run::

    python docs/foxglove/render_scene.py run.mcap docs/foxglove/scene.png [--poses N]

It reads only the log's scene channels (``/tf``, ``/scene/arm``, ``/scene/task``,
``/scene/path``; ``reflexd.daemon.runlog.scene``) and draws what Foxglove's 3D
panel would: the board and the obstacle boxes, the planned path, the path the tool
took, and the arm's links at ``--poses`` instants (the last one solid), each
composed from the ``/tf`` chain the way a viewer does. It is a rendering of the
logged messages, not a screenshot of Foxglove.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

FRAMES = ("board", "device", "base", "upper_arm", "lower_arm", "tool")


def rotate(q, v):
    """v rotated by the unit quaternion q = (x, y, z, w)."""
    u, w = np.asarray(q[:3], dtype=float), float(q[3])
    v = np.asarray(v, dtype=float)
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def qmul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def frame_poses(tf_msg):
    """Every frame's (position, quaternion) in ``board`` from one ``/tf`` message."""
    by_child = {t["child_frame_id"]: t for t in tf_msg["transforms"]}
    poses = {"board": (np.zeros(3), (0.0, 0.0, 0.0, 1.0))}
    for parent, child in zip(FRAMES, FRAMES[1:], strict=False):
        p, q = poses[parent]
        t = by_child[child]
        tr, r = t["translation"], t["rotation"]
        poses[child] = (p + rotate(q, [tr["x"], tr["y"], tr["z"]]), qmul(q, (r["x"], r["y"], r["z"], r["w"])))
    return poses


def _xyz(d):
    return np.array([d["x"], d["y"], d["z"]], dtype=float)


def _quat(d):
    return (d["x"], d["y"], d["z"], d["w"])


def read_scene(path: Path):
    tfs, arm, task, real = [], None, None, None
    with open(path, "rb") as f:
        topics = ["/tf", "/scene/arm", "/scene/task", "/scene/path"]
        for _, ch, m in make_reader(f).iter_messages(topics=topics):
            d = json.loads(m.data)
            if ch.topic == "/tf":
                tfs.append(d)
            elif ch.topic == "/scene/arm" and arm is None:
                arm = d
            elif ch.topic == "/scene/task":
                task = d
            elif d["entities"]:
                real = d
    if not tfs or arm is None or task is None:
        raise SystemExit(f"{path}: no scene channels (a log of an older reflexd, or without a task)")
    return tfs, arm, task, real


def _box_faces(c, s):
    lo, hi = c - s / 2, c + s / 2
    x = [lo[0], hi[0]]
    y = [lo[1], hi[1]]
    z = [lo[2], hi[2]]
    corners = np.array([[x[i], y[j], z[k]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    idx = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    return [corners[list(f)] for f in idx]


def draw_task(ax, task):
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    for e in task["entities"]:
        for cube in e["cubes"]:
            c, s, col = _xyz(cube["pose"]["position"]), _xyz(cube["size"]), cube["color"]
            rgba = (col["r"], col["g"], col["b"], 0.35 if e["id"] == "board" else 0.7)
            ax.add_collection3d(Poly3DCollection(_box_faces(c, s), facecolor=rgba, edgecolor=(0, 0, 0, 0.3),
                                                 linewidths=0.4))
        for line in e["lines"]:
            pts = np.array([[p["x"], p["y"], p["z"]] for p in line["points"]])
            ax.plot(*pts.T, color="tab:blue", lw=1.8, label="planned path")
        for sp in e["spheres"]:
            c = _xyz(sp["pose"]["position"])
            col = sp["color"]
            ax.scatter(*c, color=(col["r"], col["g"], col["b"]), s=25, depthshade=False)


def draw_arm(ax, arm, tf_msg, alpha):
    poses = frame_poses(tf_msg)
    for e in arm["entities"]:
        p0, q0 = poses[e["frame_id"]]
        for cyl in e["cylinders"]:
            centre = p0 + rotate(q0, _xyz(cyl["pose"]["position"]))
            axis = rotate(qmul(q0, _quat(cyl["pose"]["orientation"])), [0.0, 0.0, 1.0])
            half = 0.5 * cyl["size"]["z"] * axis
            seg = np.array([centre - half, centre + half])
            ax.plot(*seg.T, color=(0.35, 0.37, 0.42, alpha), lw=5 if e["id"] != "base" else 9,
                    solid_capstyle="round")
        for sp in e["spheres"]:
            c = p0 + rotate(q0, _xyz(sp["pose"]["position"]))
            col = sp["color"]
            ax.scatter(*c, color=(col["r"], col["g"], col["b"], alpha), s=18, depthshade=False)


def render(log: Path, out: Path, poses: int = 4) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tfs, arm, task, real = read_scene(log)
    fig = plt.figure(figsize=(8, 6.5))
    ax = fig.add_subplot(projection="3d")
    draw_task(ax, task)
    if real is not None:
        pts = np.array([[p["x"], p["y"], p["z"]] for p in real["entities"][0]["lines"][0]["points"]])
        ax.plot(*pts.T, color="tab:red", lw=1.5, label="path so far (logged tool)")
    picks = np.linspace(0, len(tfs) - 1, max(1, poses)).round().astype(int)
    for i, k in enumerate(picks):
        draw_arm(ax, arm, tfs[k], 0.25 + 0.75 * (i == len(picks) - 1))
    ax.set_xlim(-0.02, 0.23)
    ax.set_ylim(-0.02, 0.23)
    ax.set_zlim(-0.01, 0.24)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("board x (m)")
    ax.set_ylabel("board y (m)")
    ax.set_zlabel("z (m)")
    ax.view_init(elev=24, azim=-118)
    handles, labels = ax.get_legend_handles_labels()
    uniq = dict(zip(labels, handles, strict=False))
    ax.legend(uniq.values(), uniq.keys(), loc="upper left", fontsize=8)
    ax.set_title("reflexd run log: the logged 3D scene messages, rendered with matplotlib\n"
                 "(board, obstacle, planned and real path, the Touch at a few instants)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--poses", type=int, default=4, help="instants the arm is drawn at (4)")
    args = ap.parse_args(argv)
    render(args.log, args.out, args.poses)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
