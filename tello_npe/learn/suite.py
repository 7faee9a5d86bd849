"""`tello-npe eval --suite robustness`: the policy and its teacher side by side, in worlds it did not train in.

One table, four groups of cells, 100 layouts a cell by default:

- home: the arenas it trained in, in the nominal world (the twin's camera, the arena's colours jittered per
  layout);
- held-out: room families no training run uses (tello_npe/arenas/heldout/);
- perturbation: one thing changed at a time, at the edge of its realistic range, in the nominal world of each
  of `PERTURBATION_ARENAS`: camera pitch -15 / +5 deg, diagonal field of view 60 / 85 deg, video latency
  0.3 s, rc scale x0.5 / x1.5, dim and bright light, vivid colours (never trained on);
- everything: all of it at once, drawn at random per episode (sim/randomize.py STRESS).

The teacher (the APF with the true obstacle positions, the one the policy imitated) flies the same layouts
in the same worlds. It does not see the camera, so only the drone's response moves its figures.

A cell meets the issue's target when the policy reaches at least 90% of the teacher's success there, and at
least 85% wherever the teacher reaches 95%; `everything` asks for 80%.
"""

from __future__ import annotations

import json
import math
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from sim.randomize import NOMINAL, STRESS, Randomization
from tello_npe.arena import ARENA_DIR, HELDOUT_DIR

HOME_ARENAS = ("simple", "complex", "lab")
HELDOUT_ARENAS = tuple(sorted(str(p.relative_to(ARENA_DIR).with_suffix("")) for p in HELDOUT_DIR.glob("*.toml")))
PERTURBATION_ARENAS = ("lab", "complex")
EVERYTHING_ARENAS = ("lab", "complex") + HELDOUT_ARENAS

PERTURBATIONS: dict[str, dict] = {
    "pitch -15 deg": {"pitch_deg": -15.0},
    "pitch +5 deg": {"pitch_deg": 5.0},
    "fov 60 deg": {"diagonal_fov_deg": 60.0},
    "fov 85 deg": {"diagonal_fov_deg": 85.0},
    "latency 0.3 s": {"latency_s": 0.3},
    "rc scale x0.5": {"rc_scale": 0.5},
    "rc scale x1.5": {"rc_scale": 1.5},
    "dim light": {"brightness": 0.5, "contrast": 0.8},
    "bright light": {"brightness": 1.6},
    "vivid colours": {"palette": "vivid"},
}
"""Name -> the Conditions fields fixed at the edge of their realistic range (the rest nominal)."""


@dataclass(frozen=True)
class Cell:
    group: str  # home | held-out | perturbation | everything
    name: str
    arena: str  # a name load_arena resolves
    world: Randomization

    @property
    def label(self) -> str:
        return f"{self.group}: {self.name}"


def arena_path(name: str) -> str:
    """A suite arena as load_arena takes it (held-out families by path)."""
    return str(ARENA_DIR / f"{name}.toml") if "/" in name else name


def robustness_cells(home=HOME_ARENAS, heldout=HELDOUT_ARENAS, perturbation_arenas=PERTURBATION_ARENAS,
                     everything_arenas=EVERYTHING_ARENAS) -> list[Cell]:
    cells = [Cell("home", a, a, NOMINAL) for a in home]
    cells += [Cell("held-out", a.split("/")[-1], arena_path(a), NOMINAL) for a in heldout]
    for a in perturbation_arenas:
        cells += [Cell("perturbation", f"{name}, {a}", a, NOMINAL.fixed(**fields))
                  for name, fields in PERTURBATIONS.items()]
    cells += [Cell("everything", f"all at once, {a.split('/')[-1]}", arena_path(a), STRESS) for a in everything_arenas]
    return cells


def _run_cell(job) -> tuple[int, str, dict]:
    i, method, model, cell, episodes, seed, teacher_escape, camera, teacher, fenced = job
    import cv2

    from tello_npe.learn.evaluate import evaluate

    cv2.setNumThreads(1)  # one cell a process, the processes side by side

    summary, _ = evaluate(model if method == "policy" else None, cell.arena, episodes, seed, method,
                          teacher_escape=teacher_escape, world=cell.world, camera=camera, teacher=teacher,
                          fenced=fenced)
    return i, method, summary


def run_suite(model: str, cells: list[Cell], episodes: int, seed: int, jobs: int = 2, teacher_escape: str = "drone",
              camera=None, progress=print, teacher_rows: list[dict] | None = None, teacher: str = "apf",
              policy_fenced: bool = False) -> list[dict]:
    """Every cell with the policy and the teacher; rows in cell order with both summaries and the verdict.

    `teacher_rows` (another run's rows, e.g. of another policy) lend their teacher figures to cells run on the
    same layouts, worlds and teacher: the teacher never sees the policy, so it need not fly them again.
    `teacher` is the one the policy learnt from (apf or routed, sim.envs.TelloNPEEnv). `policy_fenced` flies the
    policy's cells through the flight's geofence with no obstacles mapped (evaluate's `fenced`), as a flight of a
    room nobody mapped; the teacher, the task's reference, flies free either way.
    """
    lent = {}
    for r in teacher_rows or ():
        if r.get("episodes") == episodes and r.get("seed") == seed and r.get("teacher_escape") == teacher_escape \
                and r.get("teacher_kind", "apf") == teacher:
            lent[(r["group"], r["cell"], _world_key(r["world"]))] = r["teacher"]
    results: dict[tuple[int, str], dict] = {}
    for i, c in enumerate(cells):
        key = (c.group, c.name, _world_key(c.world.to_dict()))
        if key in lent:
            results[(i, "apf")] = lent[key]
    if teacher_rows is not None:
        progress(f"teacher figures lent for {len(results)} of {len(cells)} cells; the teacher flies the rest")
    work = [(i, m, model, c, episodes, seed, teacher_escape, camera, teacher, policy_fenced and m == "policy")
            for i, c in enumerate(cells)
            for m in ("policy", "apf") if (i, m) not in results]
    with ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
        futures = [pool.submit(_run_cell, job) for job in work]
        for n, future in enumerate(as_completed(futures), 1):
            i, method, summary = future.result()
            results[(i, method)] = summary
            progress(f"[{n}/{len(work)}] {cells[i].label} ({'policy' if method == 'policy' else 'teacher'}): "
                     f"success {summary['success_rate']:.0%}")
    rows = []
    for i, c in enumerate(cells):
        p, t = results[(i, "policy")], results[(i, "apf")]
        rows.append({"group": c.group, "cell": c.name, "arena": c.arena, "world": c.world.to_dict(),
                     "episodes": episodes, "seed": seed, "teacher_escape": teacher_escape, "teacher_kind": teacher,
                     "policy_fenced": policy_fenced,
                     "policy": p, "teacher": t, **verdict(c.group, p["success_rate"], t["success_rate"])})
    return rows


def _world_key(world: dict) -> str | None:
    """A cell's world as a comparable string: read through Randomization, so that a row written before a field
    existed (at its default, which draws the same worlds) matches today's cell; None for a world this version
    cannot read, which matches nothing."""
    try:
        return json.dumps(Randomization.from_dict(world).to_dict(), sort_keys=True)
    except (TypeError, ValueError):
        return None


def verdict(group: str, policy: float, teacher: float) -> dict:
    """The issue's target for a cell and whether the policy meets it."""
    if group == "everything":
        need = 0.80
    elif group == "home":
        need = None  # the home arenas have their own targets (README)
    else:
        need = 0.9 * teacher if teacher < 0.95 else max(0.85, 0.9 * teacher)
    ratio = policy / teacher if teacher > 0 else math.nan
    return {"target": need, "met": None if need is None else bool(policy >= need - 1e-9),
            "ratio": None if math.isnan(ratio) else ratio}


def format_suite(rows: list[dict]) -> str:
    head = ["group", "cell", "policy", "teacher", "ratio", "target", "met", "collisions", "timeouts"]
    lines = [head]
    for r in rows:
        p, t = r["policy"], r["teacher"]
        lines.append([r["group"], r["cell"], f"{p['success_rate']:.0%}", f"{t['success_rate']:.0%}",
                      "-" if r["ratio"] is None else f"{r['ratio']:.2f}",
                      "-" if r["target"] is None else f"{r['target']:.0%}",
                      "-" if r["met"] is None else ("yes" if r["met"] else "NO"),
                      f"{p['collision_rate']:.0%}", f"{p['timeout_rate']:.0%}"])
    widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
    out = ["  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(line, widths)))
           for line in lines]
    out.insert(1, "  ".join("-" * w for w in widths))
    met = [r["met"] for r in rows if r["met"] is not None]
    out.append(f"targets met in {sum(met)} of {len(met)} cells")
    return "\n".join(out)


def heat_map(rows: list[dict], path: Path, title: str) -> None:
    """A PNG for people: success of the policy and the teacher per cell, the policy's cell ringed red if missed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    values = np.array([[r["policy"]["success_rate"], r["teacher"]["success_rate"]] for r in rows])
    fig, ax = plt.subplots(figsize=(5.2, 0.28 * len(rows) + 1.4))
    ax.imshow(values, cmap="RdYlGn", vmin=0.0, vmax=1.0, aspect="auto")
    for i, r in enumerate(rows):
        for j in range(2):
            ax.text(j, i, f"{values[i, j]:.0%}", ha="center", va="center", fontsize=7)
        if r["met"] is False:
            ax.add_patch(plt.Rectangle((-0.5, i - 0.5), 1, 1, fill=False, edgecolor="red", linewidth=1.5))
    ax.set_xticks([0, 1], ["policy", "teacher"])
    ax.set_yticks(range(len(rows)), [f"{r['group']}: {r['cell']}" for r in rows], fontsize=7)
    ax.set_title(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
