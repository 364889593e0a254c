"""The gate a student network passes before it ships: its held-out errors against its teacher's, same set.

``eyesurg gate NAME --val DIR [DIR ...]`` evaluates the student ``NAME`` (e.g. ``microscope-student``) and its
teacher (the paper-size net of the same kind) on the same held-out images through the same decoding, and writes
the verdict into the student's card (``gate``): it ships only where, on every held-out set given, every error
is within 10 % of the teacher's and no failure rate is higher (the first set's rows are the card's table, the
others follow under ``gate["more"]``).  ``engine.student_ships`` reads that verdict; nothing else decides it.
``--dry-run`` prints the verdict and writes nothing.  Exit status: 0 ships, 1 does not, 2 nothing to judge (a
missing network or held-out set; no verdict written).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import torch

from .backend import select_backend
from .data import load_dataset
from .engine import WeightsError, load_weights
from .nets import MODEL_NAMES
from .train import DATA_KIND, _finite, evaluate, write_card

ERROR_TOLERANCE = 0.10  # a student's error may exceed its teacher's by this fraction

#: Per kind: the errors (px) held to within ``ERROR_TOLERANCE`` and the failure rates held to no higher.
#: A layer network is taught to report "no layer" on A-lines in the needle's shadow, so its failures are lit
#: A-lines it missed, layers it claimed in the shadow and rows off by more than ``train.FAIL_PX``; the rate of
#: all labelled A-lines reported empty (``layer_missed_rate``) counts those shadowed ones too.
ERRORS = {
    "microscope": ("tip_median_px", "tip_p95_px", "base_median_px", "base_p95_px"),
    "bscan": ("tip_median_px", "tip_p95_px", "base_median_px", "base_p95_px", "tip_depth_median_px"),
    "layers": ("ilm_mae_px", "rpe_mae_px", "ilm_p95_px", "rpe_p95_px"),
}
FAILURES = {
    "microscope": ("tip_fail_rate", "tip_unflagged_fail_rate", "good_rejected_rate", "not_visible_false_alarm"),
    "bscan": ("tip_fail_rate", "tip_unflagged_fail_rate", "good_rejected_rate", "not_visible_false_alarm"),
    "layers": ("layer_missed_rate_unshadowed", "layer_shadow_claimed_valid_rate", "layer_outlier_rate"),
}


def student_gate(kind: str, student: dict[str, float], teacher: dict[str, float]) -> dict[str, Any]:
    """The verdict: one row per metric (student, teacher, bound, passed) and ``ships`` when all pass."""
    rows = []
    for key in ERRORS[kind] + FAILURES[kind]:
        s, t = float(student.get(key, float("nan"))), float(teacher.get(key, float("nan")))
        if t != t:  # teacher value undefined on this set (e.g. no failures to flag): nothing to compare
            bound, ok = None, True
        else:
            bound = t * (1 + ERROR_TOLERANCE) if key in ERRORS[kind] else t
            ok = s == s and s <= bound + 1e-12
        rows.append({"metric": key, "student": s, "teacher": t, "bound": bound, "passed": bool(ok)})
    return {"ships": all(r["passed"] for r in rows), "error_tolerance": ERROR_TOLERANCE, "rows": rows}


def combined(verdicts: list[dict[str, Any]]) -> dict[str, Any]:
    """One verdict from one per held-out set: the first set's rows, the others under ``more``; it ships
    only where it ships on every set."""
    gate = {**verdicts[0], "ships": all(v["ships"] for v in verdicts)}
    if len(verdicts) > 1:
        gate["more"] = verdicts[1:]
    return gate


def gate_lines(gate: dict[str, Any]) -> list[str]:
    """The card's Markdown section for a gate verdict (one table per held-out set)."""
    verdict = "ships" if gate["ships"] else "does not ship (the teacher runs instead)"
    lines = [
        "",
        f"## Against the teacher (same held-out sets): {verdict}",
        "",
        f"Errors may exceed the teacher's by {gate['error_tolerance']:.0%}, failure rates may not exceed them, "
        "on every set.",
    ]

    def fmt(v: float | None) -> str:
        return "-" if v is None or v != v else f"{v:.4g}"

    for one in [gate, *gate.get("more", [])]:
        passed = "passed" if all(r["passed"] for r in one["rows"]) else "not passed"
        lines += [
            "",
            f"Held-out set `{one.get('val')}` ({one.get('n')} images): {passed}.",
            "",
            "| metric | student | teacher | bound | passed |",
            "|---|---|---|---|---|",
        ]
        for r in one["rows"]:
            s, t, b = fmt(r["student"]), fmt(r["teacher"]), fmt(r["bound"])
            lines.append(f"| {r['metric']} | {s} | {t} | {b} | {'yes' if r['passed'] else 'no'} |")
    return lines


def _metrics(name: str, models_dir: str, val: str, limit: int | None, threads: int | None) -> tuple[dict, dict, int]:
    model, card = load_weights(name, models_dir)
    kind = str(card.get("arch_kind", name))
    be = select_backend("cpu" if not torch.cuda.is_available() else "auto", "fp32", threads)
    ds = load_dataset(val, DATA_KIND[kind], float(card.get("scale", 2.0)), limit)
    m = evaluate(kind, model.to(be.device), ds, be.device, False, None)
    return m, card, len(ds)


def main_gate(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="eyesurg gate", description=__doc__.split("\n")[0])
    p.add_argument("net", choices=[n for n in MODEL_NAMES if n.endswith("-student")])
    p.add_argument(
        "--val",
        required=True,
        nargs="+",
        help="held-out shards directories (first: the teacher card's held-out set); the student must pass on each",
    )
    p.add_argument("--dry-run", action="store_true", help="print the verdict, write nothing")
    p.add_argument("--val-limit", type=int, default=None)
    p.add_argument("--models", default="models", help="where the student and its card are")
    p.add_argument("--teacher-models", default="models", help="where the teacher is")
    p.add_argument("--threads", type=int, default=None)
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    verdicts: list[dict[str, Any]] = []
    try:
        for val in a.val:
            student, card, n = _metrics(a.net, a.models, val, a.val_limit, a.threads)
            kind = str(card["arch_kind"])
            teacher, _, _ = _metrics(kind, a.teacher_models, val, a.val_limit, a.threads)
            verdicts.append({**student_gate(kind, student, teacher), "val": val, "n": n, "teacher": kind})
    except (WeightsError, OSError, ValueError, KeyError) as e:  # nothing to judge: no verdict is written
        print(f"eyesurg gate: {e}", file=sys.stderr)
        return 2
    gate = combined(verdicts)
    if not a.dry_run:
        card["gate"] = gate
        write_card(a.models, a.net, card)
    print(json.dumps(_finite(gate), indent=1))
    return 0 if gate["ships"] else 1
