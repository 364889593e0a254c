"""A campaign's results folder that can be resumed: what the campaign measures, and the trials it holds.

A campaign writes ``campaign.json`` when it starts: its options (everything that decides what a trial
measures; not how many processes run it, nor where it writes) and the commit it ran.  Its records are
rewritten after every trial.  ``eyesurg trials --resume --out DIR`` goes on from those records with the
same options, on the same commit, and runs only the trials the folder does not hold yet; the pinned
inputs (galvo calibration, deployment profile, weights) are the folder's and the repository's as they
were.  Any difference is refused with what differs: a campaign of mixed code or settings is no campaign.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from eyesurg.trials.report import TrialResult, load_records

CAMPAIGN_FILE = "campaign.json"
#: How a campaign runs, not what it measures.
RUN_OPTIONS = frozenset({"workers", "out", "resume", "combine", "record"})


class ResumeError(ValueError):
    """The results folder cannot be resumed with these options."""


def campaign_options(args: argparse.Namespace) -> dict[str, Any]:
    """The options that decide what the campaign's trials measure, as JSON values."""
    opts = {k: v for k, v in sorted(vars(args).items()) if k not in RUN_OPTIONS}
    return json.loads(json.dumps(opts, default=str))


def open_campaign(out: Path, args: argparse.Namespace, provenance: dict[str, Any]) -> list[TrialResult]:
    """Start the campaign in ``out`` (``campaign.json``), or with ``args.resume`` check that it may go on
    there and return the trials it already holds."""
    opts = campaign_options(args)
    path = out / CAMPAIGN_FILE
    if not getattr(args, "resume", False):
        out.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"options": opts, "commit": provenance.get("commit", "")}, indent=1))
        return []
    if not path.is_file():
        raise ResumeError(f"{out} holds no {CAMPAIGN_FILE}: no campaign to resume there")
    was = json.loads(path.read_text())
    differs = [
        f"{k}: {was['options'].get(k)!r} then, {opts.get(k)!r} now"
        for k in sorted(set(was["options"]) | set(opts))
        if was["options"].get(k) != opts.get(k)
    ]
    if differs:
        raise ResumeError(f"{out} was started with other options ({'; '.join(differs)})")
    if was.get("commit") != provenance.get("commit"):
        raise ResumeError(f"{out} was started on commit {was.get('commit')}, this is {provenance.get('commit')}")
    records = out / "trials.json"
    return load_records(records) if records.is_file() else []


def in_plan_order(results: list[TrialResult], ids: list[str]) -> list[TrialResult]:
    """The records in the order of the campaign's plan (resumed ones first came from an earlier run)."""
    rank = {tid: i for i, tid in enumerate(ids)}
    return sorted(results, key=lambda r: rank.get(r.trial_id, len(rank)))
