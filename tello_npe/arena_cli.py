"""`tello-npe arena show|check NAME|FILE`: draw an arena from above, or just validate it."""

from __future__ import annotations

import argparse
import math

import numpy as np

from tello_npe.arena import ArenaError, load_arena


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    show = sub.add_parser("show", help="draw a top-down map to a PNG")
    show.add_argument("arena", help="simple, complex, lab or a path to an arena TOML file")
    show.add_argument("--out", required=True, help="PNG file to write")
    show.add_argument("--seed", type=int, default=0, help="seed of the layout drawn (random arenas)")
    show.add_argument("--layouts", type=int, default=1,
                      help="overlay this many seeded layouts (faint) to show the spread of random ones")
    check = sub.add_parser("check", help="validate an arena file and print a summary")
    check.add_argument("arena")


def draw(arena, path: str, seed: int = 0, layouts: int = 1) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon, Rectangle

    lo, hi = arena.bounds_min, arena.bounds_max
    span = hi[:2] - lo[:2]
    fig, ax = plt.subplots(figsize=(9.0, 1.6 + 9.0 * span[1] / span[0]), dpi=110)
    ax.add_patch(Rectangle(lo[:2], *span, fill=False, lw=2.5, ec="black", label="bounds (walls)"))
    m = arena.geofence_margin
    ax.add_patch(Rectangle(lo[:2] + m, *(span - 2 * m), fill=False, lw=1, ls="--", ec="tab:red",
                           label=f"geofence (bounds - {m:g} m)"))

    def obstacle_patch(o, alpha, label=None):
        color = o.color or arena.obstacle_color
        edge = "0.25"
        if o.shape == "cylinder":
            return Circle((o.x, o.y), o.radius, fc=color, ec=edge, alpha=alpha, label=label)
        hx, hy = o.size[0] / 2, o.size[1] / 2
        c, s = math.cos(o.yaw), math.sin(o.yaw)
        corners = [(o.x + c * x - s * y, o.y + s * x + c * y) for x, y in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]
        return Polygon(corners, closed=True, fc=color, ec=edge, alpha=alpha, label=label)

    rng = np.random.default_rng(seed)
    shown = [arena.sample_layout(rng) for _ in range(max(1, layouts))]
    for extra in shown[1:]:
        for o in extra.obstacles:
            ax.add_patch(obstacle_patch(o, 0.15))
    layout = shown[0]
    for i, o in enumerate(layout.obstacles):
        ax.add_patch(obstacle_patch(o, 0.9, "obstacle" if i == 0 else None))
        ax.annotate(f"{o.height:.1f} m", (o.x, o.y), ha="center", va="center", fontsize=7, color="0.1")
    # Where the drone's centre may not go (collision clearance around every obstacle).
    for i, o in enumerate(layout.obstacles):
        if o.shape == "cylinder":
            ax.add_patch(Circle((o.x, o.y), o.radius + arena.collision_clearance, fill=False, ls=":", ec="0.4",
                                label=f"collision clearance ({arena.collision_clearance:g} m)" if i == 0 else None))

    sx, sy = arena.start_xy
    ax.plot(sx, sy, "o", ms=9, color="tab:blue", label="start")
    if arena.start_jitter:
        j = arena.start_jitter
        ax.add_patch(Rectangle((sx - j, sy - j), 2 * j, 2 * j, fill=False, ec="tab:blue", ls=":"))
    ax.annotate("", xy=(sx + math.cos(arena.start_yaw), sy + math.sin(arena.start_yaw)), xytext=(sx, sy),
                arrowprops=dict(arrowstyle="->", color="tab:blue", lw=2))
    for name, g in arena.goals.items():
        ax.plot(g.position[0], g.position[1], "*", ms=16, color="tab:orange", label=f"goal '{name}'")
        ax.add_patch(Circle(g.position[:2], g.radius, fill=False, ec="tab:orange", lw=1.5))
        ax.annotate(name, g.position[:2], xytext=(6, 6), textcoords="offset points", color="tab:orange")

    # Scale bar: 1 m in small rooms, 5 m in halls.
    bar = 1.0 if span[0] <= 12 else 5.0
    bx, by = lo[0] + 0.3, lo[1] - 0.06 * span[1]
    ax.plot([bx, bx + bar], [by, by], color="black", lw=3, solid_capstyle="butt", clip_on=False)
    ax.text(bx + bar / 2, by - 0.03 * span[1], f"{bar:g} m", ha="center", va="top", fontsize=9)
    ax.set_xlim(lo[0] - 0.05 * span[0], hi[0] + 0.05 * span[0])
    ax.set_ylim(lo[1] - 0.14 * span[1], hi[1] + 0.05 * span[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, lw=0.3, alpha=0.5)
    what = f"layout seed {seed}" + (f", {layouts} layouts overlaid" if layouts > 1 else "")
    ax.set_title(f"arena '{arena.name}': {span[0]:g} x {span[1]:g} x {hi[2] - lo[2]:g} m, {what}\n"
                 f"{arena.description}", fontsize=10)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    fig.tight_layout()
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    try:
        arena = load_arena(args.arena)
        if args.action == "check":
            layout = arena.sample_layout(np.random.default_rng(0))
            print(f"{arena.source}: ok: '{arena.name}', bounds {arena.bounds_min.tolist()} .. "
                  f"{arena.bounds_max.tolist()}, goals {', '.join(arena.goals)}, "
                  f"{len(layout.obstacles)} obstacles per layout"
                  f"{' (drawn from a seed)' if arena.generator else ''}")
            return 0
        draw(arena, args.out, args.seed, args.layouts)
    except ArenaError as e:
        print(f"error: {e}")
        return 2
    print(f"wrote {args.out}")
    return 0
