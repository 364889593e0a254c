"""Run every benchmark (``bench/bench_*.py``), collect their JSON and write ``results/SUMMARY.md``.

``python -m bench.run`` (or ``make bench``); ``--only NAME`` runs a subset.  Each benchmark writes
``bench/results/<name>.json`` itself; this script adds the Markdown summary of the headline figures.
A benchmark that also writes its own table (``results/<name>.md``, e.g. ``estop``) is summarized by it.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"


def _flatten(prefix: str, obj: object, out: list[tuple[str, str]], depth: int = 0) -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k == "machine":
                continue
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out, depth + 1)
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:12]):
            _flatten(f"{prefix}[{i}]", v, out, depth + 1)
    elif isinstance(obj, float):
        out.append((prefix, f"{obj:.4g}"))
    else:
        out.append((prefix, str(obj)))


def summarize() -> str:
    lines = ["# Benchmark results", "", f"Written {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.", ""]
    for path in sorted(RESULTS.glob("*.json")):
        own = path.with_suffix(".md")
        if own.exists():
            body = [line for line in own.read_text().splitlines() if not line.startswith("# ")]
            lines += [f"## {path.stem}", *body, ""]
            continue
        data = json.loads(path.read_text())
        mach = data.get("machine", {})
        lines += [
            f"## {path.stem}",
            "",
            f"Machine: {mach.get('cpu', '?')}, {mach.get('cores', '?')} cores.",
            "",
            "| figure | value |",
            "|---|---|",
        ]
        rows: list[tuple[str, str]] = []
        _flatten("", data, rows)
        lines += [f"| {k} | {v} |" for k, v in rows if k != "benchmark"][:80]
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.run")
    ap.add_argument("--only", action="append", default=None, help="benchmark name, e.g. transport")
    args = ap.parse_args(argv)
    scripts = sorted(HERE.glob("bench_*.py"))
    if args.only:
        scripts = [s for s in scripts if s.stem.removeprefix("bench_") in args.only]
    failed = []
    for s in scripts:
        print(f"== {s.stem}", flush=True)
        r = subprocess.run([sys.executable, str(s)], cwd=HERE.parent)
        if r.returncode != 0:
            failed.append(s.stem)
    (RESULTS / "SUMMARY.md").write_text(summarize())
    print(f"summary: {RESULTS / 'SUMMARY.md'}")
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
