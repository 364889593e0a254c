"""Whether two campaigns on the same seeds agree: the lockstep runtime's prediction against the live system.

    eyesurg agreement results/lockstep-30 results/live-30 [--out results/agreement]

The lockstep runtime is a way to study the live stack, and its results count only as far as they predict it.
Two campaigns agree when the successes differ by at most ``MAX_SUCCESS_DIFF`` trials and the means of the
navigation error, the insertion error and the trial duration (successful trials) differ by at most
``MAX_RELATIVE_DIFF`` of the reference campaign's (the first).  Welch's t-test of each metric is reported
beside it (no pass/fail on p: with 30 trials a real but small difference can be significant and still
within the bound).  Only seeds present in both campaigns are compared.  Writes ``agreement.json`` and
``agreement.md`` and exits 1 when the campaigns disagree.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from eyesurg.trials.metrics import mean_std, two_sided_ttest
from eyesurg.trials.report import TrialResult, load_records

MAX_SUCCESS_DIFF = 1
MAX_RELATIVE_DIFF = 0.30
METRICS = {"nav_l2_um": "navigation error L2 (µm)", "insertion_um": "insertion error (µm)", "total_s": "duration (s)"}


def _by_seed(results: list[TrialResult]) -> dict[int, TrialResult]:
    return {r.seed: r for r in results}


def compare(reference: list[TrialResult], other: list[TrialResult]) -> dict[str, Any]:
    """The verdict on the seeds both campaigns ran: successes, then each metric's means and Welch test."""
    a, b = _by_seed(reference), _by_seed(other)
    seeds = sorted(set(a) & set(b))
    ra, rb = [a[s] for s in seeds], [b[s] for s in seeds]
    ok_a, ok_b = sum(r.success for r in ra), sum(r.success for r in rb)
    rows = []
    for key, label in METRICS.items():
        va = [r.metrics.get(key, math.nan) for r in ra if r.success]
        vb = [r.metrics.get(key, math.nan) for r in rb if r.success]
        (ma, sa), (mb, sb) = mean_std(va), mean_std(vb)
        rel = abs(mb - ma) / abs(ma) if math.isfinite(ma) and math.isfinite(mb) and ma else math.nan
        tt = two_sided_ttest(va, vb)
        rows.append(
            {
                "metric": key,
                "label": label,
                "reference": [ma, sa],
                "other": [mb, sb],
                "relative_diff": rel,
                "welch_t": tt.t,
                "welch_p": tt.p,
                "agrees": bool(math.isfinite(rel) and rel <= MAX_RELATIVE_DIFF),
            }
        )
    successes_agree = abs(ok_a - ok_b) <= MAX_SUCCESS_DIFF
    disagreeing = [s for s in seeds if a[s].success != b[s].success]
    return {
        "seeds": seeds,
        "n": len(seeds),
        "successes": [ok_a, ok_b],
        "successes_agree": successes_agree,
        "seeds_with_different_outcome": disagreeing,
        "metrics": rows,
        "agree": bool(seeds) and successes_agree and all(r["agrees"] for r in rows),
        "bounds": {"max_success_diff": MAX_SUCCESS_DIFF, "max_relative_diff": MAX_RELATIVE_DIFF},
    }


def markdown(verdict: dict[str, Any], names: tuple[str, str]) -> str:
    def ms(v: list[float]) -> str:
        return "n/a" if not math.isfinite(v[0]) else f"{v[0]:.1f} ± {v[1]:.1f}"

    ok_a, ok_b = verdict["successes"]
    lines = [
        f"# Agreement: `{names[0]}` (reference) against `{names[1]}`",
        "",
        f"{verdict['n']} seeds in both; successes {ok_a} and {ok_b} "
        f"({'within' if verdict['successes_agree'] else 'beyond'} {MAX_SUCCESS_DIFF}); "
        f"verdict: **{'agree' if verdict['agree'] else 'disagree'}**.",
        "",
        "| metric | reference | other | difference | Welch t | p | within 30 % |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in verdict["metrics"]:
        rel = "n/a" if not math.isfinite(r["relative_diff"]) else f"{r['relative_diff']:.0%}"
        lines.append(
            f"| {r['label']} | {ms(r['reference'])} | {ms(r['other'])} | {rel} | {r['welch_t']:.2f} | "
            f"{r['welch_p']:.3g} | {'yes' if r['agrees'] else 'no'} |"
        )
    if verdict["seeds_with_different_outcome"]:
        lines += ["", f"Seeds with a different outcome: {verdict['seeds_with_different_outcome']}."]
    return "\n".join(lines) + "\n"


def _finite(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    return x


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="eyesurg agreement", description=__doc__.split("\n")[0])
    ap.add_argument("reference", type=Path, help="campaign folder (with trials.json), e.g. the lockstep one")
    ap.add_argument("other", type=Path, help="campaign folder on the same seeds, e.g. the live one")
    ap.add_argument("--out", type=Path, default=None, help="where agreement.json/.md go (default: OTHER)")
    a = ap.parse_args(argv)
    for d in (a.reference, a.other):
        if not (d / "trials.json").is_file():
            print(f"eyesurg agreement: {d / 'trials.json'} does not exist", file=sys.stderr)
            return 2
    verdict = compare(load_records(a.reference / "trials.json"), load_records(a.other / "trials.json"))
    verdict["campaigns"] = [str(a.reference), str(a.other)]
    out = a.out or a.other
    out.mkdir(parents=True, exist_ok=True)
    (out / "agreement.json").write_text(json.dumps(_finite(verdict), indent=1))
    text = markdown(verdict, (a.reference.name, a.other.name))
    (out / "agreement.md").write_text(text)
    print(text)
    return 0 if verdict["agree"] else 1
