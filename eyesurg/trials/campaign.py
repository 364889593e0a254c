"""``eyesurg trials``: the paper's campaign on the twin (30 autonomous trials over 3 eyes by default).

``--runtime lockstep`` (default) runs every trial in one process on a simulated clock,
deterministically by seed; ``--runtime live`` drives the real services over Zenoh in real time
(start them first with ``eyesurg up``, or pass ``--start-stack``).  ``--mode robot-assisted`` runs
the paper's baseline.  Every trial is recorded, failed ones with their reason.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from tqdm import tqdm

from eyesurg.trials.harness import ASSISTED, AUTONOMOUS, OperatorConfig, TrialProcedure
from eyesurg.trials.report import TrialResult, figures, load_records, markdown_report, trial_plan, write_records
from eyesurg.trials.resume import ResumeError, in_plan_order, open_campaign

PAPER_EYES = ("eye1", "eye2", "eye3")
#: Robustness trials' seeds start here unless --seed says otherwise: never those of the shipped campaigns.
CONDITIONS_SEED0 = 10_000


def parse(argv: list[str] | None) -> argparse.Namespace:
    ap = _parser()
    return _validated(ap, ap.parse_args(argv))


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="eyesurg trials", description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=None, help="number of trials (default 30; 10 robot-assisted)")
    ap.add_argument("--eyes", type=int, default=3, help="number of eyes, cycled over eye1..eyeM")
    ap.add_argument("--runtime", choices=("lockstep", "live"), default="lockstep")
    ap.add_argument("--mode", choices=("autonomous", "robot-assisted"), default="autonomous")
    ap.add_argument(
        "--seed", type=int, default=None, help=f"first trial's seed (default 0; {CONDITIONS_SEED0} with --family)"
    )
    ap.add_argument("--out", type=Path, default=None, help="results folder (default results/trials-<time>)")
    ap.add_argument(
        "--bscan-hz",
        type=float,
        default=None,
        help="limit the B-scan rate reaching inference (11 reproduces the paper's link)",
    )
    ap.add_argument(
        "--perception-hz",
        type=float,
        default=None,
        metavar="HZ",
        help="lockstep: the rate each network keeps up with (default 15 for both views); a slower "
        "machine's rate gives a campaign it can run",
    )
    ap.add_argument(
        "--profile",
        default=None,
        metavar="NAME",
        help="lockstep: a deployment profile (deploy/profiles/NAME.latency.json): its rates, and each "
        "network's compute time and the hops between hosts as latency",
    )
    ap.add_argument(
        "--workers",
        type=int,
        default=1,
        metavar="N",
        help="lockstep: run the trials on N processes (same records, in the same order; the cores split between them)",
    )
    ap.add_argument("--connect", default=None, help="live: router endpoint (default tcp/127.0.0.1:7447)")
    ap.add_argument("--record", action="store_true", help="live: record every trial to MCAP")
    ap.add_argument("--models", default=None, help="lockstep: weights directory (default models/)")
    ap.add_argument(
        "--networks",
        choices=("paper", "student"),
        default=None,
        help="the paper's networks or the students (services/inference/nets.py SIZES); default: lockstep "
        "the paper's, live the inference service's own choice (`networks: auto`)",
    )
    ap.add_argument(
        "--conditions",
        type=Path,
        default=None,
        metavar="FILE",
        help="lockstep: condition families (default with --family: shared/twin/config/conditions.yaml)",
    )
    ap.add_argument(
        "--family",
        action="append",
        default=None,
        metavar="NAME",
        help="lockstep: run --n trials of each named family (repeatable; 'all': every family in the file)",
    )
    ap.add_argument(
        "--resume",
        action="store_true",
        help="go on with the campaign in --out: run only the trials it does not hold yet (same options, same "
        "commit; eyesurg/trials/resume.py)",
    )
    ap.add_argument(
        "--combine",
        type=Path,
        nargs="+",
        default=None,
        metavar="DIR",
        help="run nothing: one report (tables, t-test, figures) from these campaigns' trials.json",
    )
    return ap


def _validated(ap: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.Namespace:
    if args.n is None:
        args.n = 30 if args.mode == "autonomous" else 10
    if args.n < 1:
        ap.error("--n must be at least 1")
    args.families = _families(ap, args)
    if args.seed is None:
        args.seed = CONDITIONS_SEED0 if args.families is not None else 0
    if not 1 <= args.eyes <= 9:
        ap.error("--eyes must be between 1 and 9")
    if args.bscan_hz is not None and not 0 < args.bscan_hz <= 1000:
        ap.error("--bscan-hz must be in (0, 1000]")
    if args.profile is not None:
        from eyesurg.runtime.latency import load_profile

        try:
            load_profile(args.profile)
        except (OSError, ValueError, KeyError) as exc:
            ap.error(f"--profile: {exc}")
    if args.networks is None and args.runtime == "lockstep":
        args.networks = "paper"
    if not 1 <= args.workers <= 256:
        ap.error("--workers must be between 1 and 256")
    if args.workers > 1 and args.runtime != "lockstep":
        ap.error("--workers runs lockstep trials (a live campaign runs one stack at a time)")
    if args.perception_hz is not None and not 0.5 <= args.perception_hz <= 100:
        ap.error("--perception-hz must be in [0.5, 100]")
    for d in args.combine or []:
        if not (d / "trials.json").is_file():
            ap.error(f"--combine: {d} holds no trials.json (is it a campaign's results folder?)")
    return args


def _families(ap: argparse.ArgumentParser, args: argparse.Namespace) -> list[Any] | None:
    """The condition families ``--conditions``/``--family`` ask for (None: a plain campaign)."""
    if args.conditions is None and not args.family:
        return None
    from shared.twin.conditions import load_families

    if args.runtime != "lockstep":
        ap.error("--conditions/--family run on the lockstep runtime")
    try:
        known = load_families(args.conditions)
    except (OSError, ValueError) as exc:
        ap.error(f"--conditions: {exc}")
    names = args.family or ["all"]
    if "all" in names:
        names = list(known)
    bad = [n for n in names if n not in known]
    if bad:
        ap.error(f"--family: unknown {bad} (known: {', '.join(known)})")
    return [known[n] for n in names]


def eye_names(m: int) -> list[str]:
    from shared.twin.config import list_eyes

    known = [e for e in list_eyes() if e.startswith("eye")]
    names = [f"eye{i + 1}" for i in range(m)]
    missing = [n for n in names if n not in known]
    if missing:
        raise SystemExit(f"eyes {missing} are not defined in the twin's eyes.yaml (known: {known})")
    return names


def lockstep_config(args: argparse.Namespace, **kw: Any) -> Any:
    """The lockstep configuration a campaign's options ask for."""
    from eyesurg.runtime.lockstep import LockstepConfig

    profile = None
    if args.profile:
        from eyesurg.runtime.latency import load_profile

        profile = load_profile(args.profile)
    cfg = LockstepConfig(mode=args.mode, models_dir=args.models, networks=args.networks, profile=profile, **kw)
    if args.perception_hz is not None:
        cfg.infer_microscope_hz = cfg.infer_bscan_hz = float(args.perception_hz)
    if args.bscan_hz is not None:
        cfg.infer_bscan_hz = min(cfg.infer_bscan_hz, args.bscan_hz)
        cfg.bscan_hz = min(cfg.bscan_hz, args.bscan_hz)
    return cfg


def lockstep_trial_id(mode: str, eye: str, seed: int, conditions: Any = None) -> str:
    prefix = f"{conditions.family}-" if conditions is not None else ""
    return f"{prefix}{mode[:4]}-{eye.replace(':', '')}-{seed}"


def run_lockstep_trial(
    eye: str, seed: int, args: argparse.Namespace, engine: Any, cal_dir: str, conditions: Any = None
) -> TrialResult:
    from eyesurg.runtime.lockstep import LockstepRig
    from services.oct.calibration import CalibrationError

    mode = args.mode
    cfg = lockstep_config(args, eye=eye, seed=seed, engine=engine, calibration_dir=cal_dir, conditions=conditions)
    t0 = time.perf_counter()
    tid = lockstep_trial_id(mode, eye, seed, conditions)
    cond = conditions.to_dict() if conditions is not None else {}
    try:
        rig = LockstepRig(cfg)
    except CalibrationError as e:  # the rig cannot track the tool: a failed trial, not a failed campaign
        return TrialResult(tid, eye, mode, seed, False, f"galvo calibration refused: {e}", conditions=cond)
    try:
        states = ASSISTED if mode == "robot-assisted" else AUTONOMOUS
        out = TrialProcedure(rig, seed, OperatorConfig(), states).run()
        fired = list(rig.events_fired)
    finally:
        rig.close()
    return TrialResult(
        tid,
        eye,
        mode,
        seed,
        out.success,
        out.failure,
        out.interventions,
        out.metrics,
        out.goals,
        out.trajectory,
        time.perf_counter() - t0,
        out.notes + fired,
        cond,
        out.timeline,
    )


def calibration_dir_for(out: Path, conditions: Any) -> str:
    """One galvo calibration per camera set-up (a lab calibrates each): keyed by the camera's overrides."""
    import hashlib

    camera = (conditions.rig or {}).get("camera", {}) if conditions is not None else {}
    if not camera:
        return str(out / "calibration")
    key = hashlib.sha1(json.dumps(camera, sort_keys=True).encode()).hexdigest()[:10]
    return str(out / "calibration" / key)


#: One lockstep trial: (eye, seed, the campaign's options, its calibration folder, its conditions or None).
Job = tuple[str, int, argparse.Namespace, str, Any]


def lockstep_job(job: Job) -> TrialResult:
    """One trial in this process (a worker's or the campaign's own), on this process's engine."""
    from eyesurg.trials import pool

    eye, seed, args, cal_dir, cond = job
    return run_lockstep_trial(eye, seed, args, pool.engine(args.models, args.networks), cal_dir, cond)


def prepare_calibrations(jobs: list[Job]) -> None:
    """Make each calibration folder's galvo calibration as the first trial using it would in a serial
    run, before workers share the folder."""
    from eyesurg.runtime.lockstep import LockstepRig
    from eyesurg.trials import pool
    from services.oct.calibration import CalibrationError

    done: set[str] = set()
    for eye, seed, args, cal_dir, cond in jobs:
        if cal_dir in done:
            continue
        done.add(cal_dir)
        cfg = lockstep_config(
            args,
            eye=eye,
            seed=seed,
            engine=pool.engine(args.models, args.networks),
            calibration_dir=cal_dir,
            conditions=cond,
        )
        try:
            LockstepRig(cfg).close()
        except CalibrationError:
            pass  # refused: each trial of that rig records the refusal as its failure


def run_jobs(
    jobs: list[Job], args: argparse.Namespace, out: Path, desc: str, held: list[TrialResult] | None = None
) -> list[TrialResult]:
    """The trials, on ``--workers`` processes, with a progress bar and the records rewritten after each;
    those ``held`` (a resumed folder's) are not run again."""
    from eyesurg.trials import pool

    ids = [lockstep_trial_id(j[2].mode, j[0], j[1], j[4]) for j in jobs]
    results: list[TrialResult] = [r for r in held or [] if r.trial_id in ids]
    have = {r.trial_id for r in results}
    todo = [j for j, tid in zip(jobs, ids, strict=True) if tid not in have]
    if args.workers > 1:
        prepare_calibrations(todo)
    bar = tqdm(total=len(jobs), initial=len(results), desc=desc, unit="trial")

    def done(r: TrialResult) -> None:
        results.append(r)
        bar.update(1)
        fam = r.conditions.get("family") if r.conditions else None
        bar.set_postfix(**({"family": fam} if fam else {}), ok=sum(x.success for x in results), last=_last(r))
        write_records(in_plan_order(results, ids), out)

    pool.run_all(todo, lockstep_job, args.workers, done)
    bar.close()
    return in_plan_order(results, ids)


def _last(r: TrialResult) -> str:
    return "ok" if r.success else r.failure[:30]


def run_conditions(
    args: argparse.Namespace, eyes: list[str], out: Path, held: list[TrialResult] | None = None
) -> list[TrialResult]:
    """``--n`` lockstep trials per family, each under conditions drawn for its seed."""
    from shared.twin.conditions import sample

    jobs: list[Job] = []
    for fam in args.families:
        for i in range(args.n):
            seed = args.seed + i
            cond = sample(fam, seed, tuple(eyes), index=i)
            jobs.append((cond.eye, seed, args, calibration_dir_for(out, cond), cond))
    return run_jobs(jobs, args, out, "robustness trials", held)


def family_table(results: list[TrialResult]) -> dict[str, dict[str, Any]]:
    """Per condition family: successes and the means of the issue's metrics over successful trials."""
    import math

    fams: dict[str, list[TrialResult]] = {}
    for r in results:
        fams.setdefault(str(r.conditions.get("family", "default")), []).append(r)

    def mean(rs: list[TrialResult], k: str) -> float:
        v = [r.metrics[k] for r in rs if r.success and math.isfinite(r.metrics.get(k, math.nan))]
        return float(sum(v) / len(v)) if v else math.nan

    return {
        name: {
            "n": len(rs),
            "successful": sum(r.success for r in rs),
            "interventions": sum(r.interventions for r in rs),
            "insertion_um": mean(rs, "insertion_um"),
            "nav_l2_um": mean(rs, "nav_l2_um"),
            "total_s": mean(rs, "total_s"),
            "failures": [r.failure for r in rs if not r.success],
        }
        for name, rs in fams.items()
    }


def family_markdown(table: dict[str, dict[str, Any]], command: str) -> str:
    lines = [
        "# Robustness campaign",
        "",
        f"Command: `{command}`",
        "",
        "| family | successful | operator actions | insertion error mean (µm) | navigation L2 mean (µm) | duration (s) |",
        "|---|---|---|---|---|---|",
    ]
    for name, t in table.items():
        lines.append(
            f"| {name} | {t['successful']}/{t['n']} | {t['interventions']} | {t['insertion_um']:.1f} | "
            f"{t['nav_l2_um']:.1f} | {t['total_s']:.1f} |"
        )
    lines += ["", "Targets (issue): per family >= 9/10, insertion <= 15 µm, navigation L2 <= 25 µm.", ""]
    for name, t in table.items():
        for f in t["failures"]:
            lines.append(f"- {name}: {f}")
    return "\n".join(lines) + "\n"


def combine(dirs: list[Path], out: Path, command: str) -> int:
    """One report over several campaigns (e.g. autonomous and robot-assisted), from their records."""
    results: list[TrialResult] = []
    commands = []
    for d in dirs:
        results += load_records(d / "trials.json")
        md = d / "report.md"
        if md.is_file():
            commands += [ln.split("`")[1] for ln in md.read_text().splitlines() if ln.startswith("Command: `")]
    out.mkdir(parents=True, exist_ok=True)
    write_records(results, out)
    (out / "report.md").write_text(
        markdown_report(results, command, {"campaigns": "; ".join(f"`{c}`" for c in commands)})
    )
    figures(results, out)
    print((out / "report.md").read_text())
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    prov = provenance()  # the code as it was when the campaign started (the tree may change while it runs)
    out = args.out or Path("results") / time.strftime("trials-%Y%m%d-%H%M%S")
    command = "eyesurg trials " + " ".join(sys.argv[2:] if argv is None else argv)
    if args.combine:
        return combine(args.combine, out, command)
    if args.resume and args.out is None:
        print("eyesurg trials: --resume needs --out (the results folder to go on with)", file=sys.stderr)
        return 2
    eyes = eye_names(args.eyes)
    try:
        held = open_campaign(out, args, prov)
    except ResumeError as exc:
        print(f"eyesurg trials: {exc}", file=sys.stderr)
        return 2
    results: list[TrialResult] = []
    if args.families is not None:
        results = run_conditions(args, eyes, out, held)
        table = family_table(results)
        (out / "report.md").write_text(family_markdown(table, command))
        summary = {
            "n": len(results),
            "successful": sum(r.success for r in results),
            "runtime": "lockstep",
            "families": table,
            "conditions": str(args.conditions or "shared/twin/config/conditions.yaml"),
            "command": command,
            "resumed_with": len(held),
            **prov,
        }
        (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
        print((out / "report.md").read_text())
        return 0
    if args.runtime == "lockstep":
        cal_dir = str(out / "calibration")
        jobs: list[Job] = [(eye, seed, args, cal_dir, None) for eye, seed in trial_plan(args.n, eyes, args.seed)]
        results = run_jobs(jobs, args, out, f"{args.mode} trials", held)
    else:
        from eyesurg.runtime.live import run_live_campaign

        results = run_live_campaign(args, eyes, out, held)
    write_records(results, out)
    md = markdown_report(
        results, command, {"runtime": args.runtime, "seed": args.seed, "bscan_hz_limit": args.bscan_hz or "none"}
    )
    (out / "report.md").write_text(md)
    figures(results, out)
    print(md)
    print(f"results in {out}")
    ok = sum(r.success for r in results)
    summary = {
        "n": len(results),
        "successful": ok,
        "runtime": args.runtime,
        "mode": args.mode,
        "profile": args.profile or ("rates-only" if args.runtime == "lockstep" else "live"),
        "command": command,
        "resumed_with": len(held),
        **prov,
    }
    if args.runtime == "live":
        summary["networks"] = args.networks or "auto"
    if args.runtime == "lockstep":
        from eyesurg.runtime.lockstep import resolved_settings

        cfg = lockstep_config(args, calibration_dir=str(out / "calibration"))
        summary["settings"] = resolved_settings(cfg)
        from eyesurg.trials import pool

        engine = pool.engine(args.models, args.networks)
        summary["inference_backend"] = str(getattr(engine, "backend", ""))
        summary["networks"] = dict(getattr(engine, "sizes", {}))
        summary["workers"] = args.workers
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    return 0


def provenance() -> dict[str, Any]:
    """The code a campaign ran (commit, and whether the tree had changes outside ``results/``, where campaigns
    write their own output) and the machine it ran on."""
    import platform
    import subprocess

    root = Path(__file__).resolve().parents[2]

    def git(*a: str) -> str:
        try:
            return subprocess.run(["git", *a], cwd=root, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    cpu = ""
    try:
        cpu = next(
            (
                ln.split(":", 1)[1].strip()
                for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")
            ),
            "",
        )
    except OSError:
        pass
    return {
        "commit": git("rev-parse", "HEAD"),
        "tree_modified": bool(git("status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)results")),
        "cpu": cpu or platform.processor(),
        "threads": os.environ.get("OMP_NUM_THREADS", ""),
    }


if __name__ == "__main__":
    sys.exit(main())
