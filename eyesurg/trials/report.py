"""Campaign outputs: per-trial CSV and JSON, a Markdown report beside the paper's figures, PNG plots.

A trial that failed (timeout, supervisor stop, intervention) stays in every table with its reason;
summary statistics are over successful trials and say how many that is.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from eyesurg.trials.metrics import mean_std, two_sided_ttest

# The paper's results (mean ± std) for the side-by-side table.
PAPER = {
    "nav_l2_um": (20.0, 6.0),
    "nav_2d_um": (19.0, 6.0),
    "insertion_um": (26.0, 12.0),
    "insertion_depth_um": (7.0, 11.0),
    "rcm_mean_um": (6.0, 4.0),
    "total_s": (55.0, 10.8),
    "assisted_nav_2d_um": (59.0, 19.0),
}

LABELS = {
    "nav_2d_um": "2D navigation error (µm)",
    "nav_depth_um": "OCT depth error (µm)",
    "nav_l2_um": "Navigation error, L2 (µm)",
    "insertion_um": "Needle insertion error (µm)",
    "insertion_depth_um": "Insertion depth error (µm)",
    "rcm_mean_um": "RCM error, mean per trial (µm)",
    "rcm_max_um": "RCM error, max per trial (µm)",
    "navigation_s": "Navigation duration (s)",
    "insertion_s": "Insertion duration (s)",
    "total_s": "Total duration (s)",
    "ade_um": "Insertion ADE (µm)",
    "fde_um": "Insertion FDE (µm)",
}


def trial_plan(n: int, eyes: list[str], seed0: int) -> list[tuple[str, int]]:
    """A campaign's trials in order: (eye, seed), the eyes cycled, one seed per trial from ``seed0``."""
    return [(eyes[i % len(eyes)], seed0 + i) for i in range(n)]


@dataclass
class TrialResult:
    trial_id: str
    eye: str
    mode: str  # "autonomous" | "robot-assisted"
    seed: int
    success: bool
    failure: str = ""
    interventions: int = 0
    metrics: dict[str, float] = field(default_factory=dict)
    goals: dict[str, list[float]] = field(default_factory=dict)
    trajectory: dict[str, list[list[float]]] = field(default_factory=dict)  # insertion path, for figures
    wall_s: float = 0.0
    notes: list[str] = field(default_factory=list)  # intervention reasons
    conditions: dict[str, Any] = field(default_factory=dict)  # a robustness trial's sampled conditions
    # (seconds since the trial started, task state, message) whenever the operator's screen changed
    timeline: list[tuple[float, str, str]] = field(default_factory=list)

    def row(self) -> dict[str, Any]:
        r = {
            "trial_id": self.trial_id,
            "eye": self.eye,
            "mode": self.mode,
            "seed": self.seed,
            "success": self.success,
            "failure": self.failure,
            "interventions": self.interventions,
            "wall_s": round(self.wall_s, 2),
            "notes": " | ".join(self.notes),
        }
        r.update(
            {k: (round(v, 3) if isinstance(v, float) and math.isfinite(v) else v) for k, v in self.metrics.items()}
        )
        return r


def write_records(results: list[TrialResult], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "trials.json").write_text(json.dumps([asdict(r) for r in results], indent=1))
    keys: list[str] = []
    for r in results:
        for k in r.row():
            if k not in keys:
                keys.append(k)
    with open(out / "trials.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in results:
            w.writerow(r.row())


def load_records(path: Path) -> list[TrialResult]:
    return [TrialResult(**d) for d in json.loads(Path(path).read_text())]


def _fmt(ms: tuple[float, float]) -> str:
    m, s = ms
    return "n/a" if not math.isfinite(m) else f"{m:.1f} ± {s:.1f}"


def summary_table(results: list[TrialResult]) -> dict[str, tuple[float, float]]:
    auto = [r for r in results if r.mode == "autonomous" and r.success]
    out = {k: mean_std([r.metrics.get(k, float("nan")) for r in auto]) for k in LABELS}
    assisted = [r for r in results if r.mode == "robot-assisted" and r.success]
    if assisted:
        out["assisted_nav_2d_um"] = mean_std([r.metrics.get("nav_2d_um", float("nan")) for r in assisted])
        for k in ("ade_um", "fde_um"):
            out[f"assisted_{k}"] = mean_std([r.metrics.get(k, float("nan")) for r in assisted])
    return out


def markdown_report(results: list[TrialResult], command: str, extra: dict[str, Any] | None = None) -> str:
    auto = [r for r in results if r.mode == "autonomous"]
    assisted = [r for r in results if r.mode == "robot-assisted"]
    table = summary_table(results)
    lines = ["# Trial campaign", "", f"Command: `{command}`", ""]
    if extra:
        lines += [f"- {k}: {v}" for k, v in extra.items()] + [""]
    ok = sum(r.success for r in auto)
    lines += [f"Autonomous trials: {len(auto)}, successful {ok}, interventions {sum(r.interventions for r in auto)}."]
    if assisted:
        lines += [f"Robot-assisted trials: {len(assisted)}, completed {sum(r.success for r in assisted)}."]
    lines += ["", "| metric | this system (twin) | paper |", "|---|---|---|"]
    for key, label in LABELS.items():
        paper = PAPER.get(key)
        lines.append(f"| {label} | {_fmt(table[key])} | {_fmt(paper) if paper else '—'} |")
    if assisted:
        lines.append(
            f"| Robot-assisted 2D navigation error (µm) | {_fmt(table['assisted_nav_2d_um'])} | "
            f"{_fmt(PAPER['assisted_nav_2d_um'])} |"
        )
        lines.append(f"| Robot-assisted insertion ADE (µm) | {_fmt(table['assisted_ade_um'])} | hundreds |")
        lines.append(f"| Robot-assisted insertion FDE (µm) | {_fmt(table['assisted_fde_um'])} | hundreds |")
        tt = two_sided_ttest(
            [r.metrics.get("nav_2d_um", math.nan) for r in auto if r.success],
            [r.metrics.get("nav_2d_um", math.nan) for r in assisted if r.success],
        )
        lines += [
            "",
            f"Two-sided t-test (Welch) of 2D navigation error, autonomous vs robot-assisted: "
            f"t = {tt.t:.2f}, p = {tt.p:.3g} (paper: p = 4.15e-12).",
        ]
    failed = [r for r in results if not r.success]
    if failed:
        lines += ["", "## Failed trials", "", "| trial | eye | mode | reason |", "|---|---|---|---|"]
        lines += [f"| {r.trial_id} | {r.eye} | {r.mode} | {r.failure} |" for r in failed]
    lines += [
        "",
        "## Per trial",
        "",
        "| trial | eye | ok | nav L2 µm | insertion µm | depth µm | RCM µm | total s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        g = r.metrics.get
        lines.append(
            f"| {r.trial_id} | {r.eye} | {'yes' if r.success else 'no'} | {g('nav_l2_um', math.nan):.1f} | "
            f"{g('insertion_um', math.nan):.1f} | {g('insertion_depth_um', math.nan):.1f} | "
            f"{g('rcm_mean_um', math.nan):.1f} | {g('total_s', math.nan):.1f} |"
        )
    lines += ["", "Figures: `metrics.png` (box plots), `durations.png`, `trajectories.png`, `ade_fde.png`."]
    return "\n".join(lines) + "\n"


def figures(results: list[TrialResult], out: Path) -> list[Path]:
    """The paper's results figure as PNGs: metric box plots, durations, trajectories, ADE/FDE."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    auto = [r for r in results if r.mode == "autonomous" and r.success]
    assisted = [r for r in results if r.mode == "robot-assisted" and r.success]
    paths: list[Path] = []

    def vals(rs: list[TrialResult], k: str) -> list[float]:
        v = [r.metrics[k] for r in rs if k in r.metrics and math.isfinite(r.metrics[k])]
        return v or [math.nan]  # an empty box keeps its place on the axis

    def boxes(ax: Any, series: list[tuple[str, list[TrialResult], str]], title: str, unit: str) -> None:
        ax.boxplot([vals(rs, k) for _, rs, k in series], tick_labels=[name for name, _, _ in series])
        ax.set_title(title)
        ax.set_ylabel(unit)

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        p = out / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    fig, axes = plt.subplots(1, 4, figsize=(14, 3.6))
    boxes(
        axes[0],
        [("2D", auto, "nav_2d_um"), ("depth", auto, "nav_depth_um"), ("L2", auto, "nav_l2_um")],
        "A: navigation",
        "µm",
    )
    boxes(axes[1], [("L2", auto, "insertion_um"), ("depth", auto, "insertion_depth_um")], "B: insertion", "µm")
    boxes(axes[2], [("mean", auto, "rcm_mean_um")], "C: RCM", "µm")
    boxes(axes[3], [("autonomous", auto, "nav_2d_um"), ("assisted", assisted, "nav_2d_um")], "E: 2D nav, modes", "µm")
    save(fig, "metrics.png")

    fig, ax = plt.subplots(figsize=(5, 3.6))
    boxes(
        ax,
        [("navigation", auto, "navigation_s"), ("insertion", auto, "insertion_s"), ("total", auto, "total_s")],
        "D: duration by task",
        "s",
    )
    save(fig, "durations.png")

    fig, ax = plt.subplots(figsize=(6, 4))
    for rs, colour, label in ((auto, "tab:blue", "autonomous"), (assisted, "tab:red", "robot-assisted")):
        for i, r in enumerate(rs):
            path = np.asarray(r.trajectory.get("tip_m", []), float)
            if len(path) > 1:
                ax.plot(
                    (path[:, 0] - path[0, 0]) * 1e3,
                    (path[:, 2] - path[0, 2]) * 1e3,
                    color=colour,
                    alpha=0.5,
                    lw=1,
                    label=label if i == 0 else None,
                )
    ax.set_xlabel("x from start (mm)")
    ax.set_ylabel("z from start (mm)")
    ax.set_title("F/G: tip trajectories, side view")
    ax.legend()
    save(fig, "trajectories.png")

    fig, ax = plt.subplots(figsize=(5, 3.6))
    boxes(
        ax,
        [
            ("ADE auto", auto, "ade_um"),
            ("FDE auto", auto, "fde_um"),
            ("ADE assist", assisted, "ade_um"),
            ("FDE assist", assisted, "fde_um"),
        ],
        "H: deviation from the insertion axis",
        "µm",
    )
    save(fig, "ade_fde.png")
    return paths
