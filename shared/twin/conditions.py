"""Condition families for robustness campaigns: what the twin samples per trial, and what happens mid-trial.

A family names ranges of rig parameters (any field of ``TwinConfig``, nested as in ``rig.yaml``), the
eyes to use and events during the trial.  A value is a literal, ``{uniform: [lo, hi]}`` or
``{choice: [a, b, ...]}``.  ``eye: unseen`` draws an eye no network trained on and no shipped
campaign uses (``seed:<n>`` from a range of its own).  An event fires a drawn time after navigation
starts: ``magnification`` multiplies the zoom by a drawn factor (the microscope's zoom knob),
``breathing`` changes the breathing's amplitude and frequency.

``sample(family, seed)`` is deterministic: the same family and seed give the same conditions on
every machine.  Only the twin and evaluation read what it draws.
"""

from __future__ import annotations

import dataclasses
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from shared.twin.config import TwinConfig, _from_dict, load_twin_config

CONDITIONS_YAML = Path(__file__).with_name("config") / "conditions.yaml"
EVENT_KINDS = ("magnification", "breathing")
#: Unseen eyes are ``seed:<n>`` with n from here on: training eyes use small seeds, trial eyes are named.
UNSEEN_EYE_SEED0 = 500_000


@dataclass(frozen=True)
class Event:
    kind: str  # one of EVENT_KINDS
    after_start_s: float  # after navigation starts
    values: dict[str, float] = field(default_factory=dict)  # magnification: factor; breathing: amp_m, hz


@dataclass(frozen=True)
class Conditions:
    family: str
    eye: str
    rig: dict[str, Any]  # overrides of TwinConfig, nested
    events: tuple[Event, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "family": self.family,
            "eye": self.eye,
            "rig": self.rig,
            "events": [dataclasses.asdict(e) for e in self.events],
        }

    def twin_config(self, base: TwinConfig | None = None) -> TwinConfig:
        return apply_overrides(base or load_twin_config(), self.rig)


@dataclass(frozen=True)
class Family:
    name: str
    description: str = ""
    rig: dict[str, Any] = field(default_factory=dict)
    eye: str = "trial"  # "trial": eye1..eye3 in turn; "unseen": a new eye per trial; or an eye's name
    events: tuple[dict[str, Any], ...] = ()


def apply_overrides(cfg: TwinConfig, overrides: dict[str, Any]) -> TwinConfig:
    """``cfg`` with nested ``overrides`` (unknown keys are errors, as in rig.yaml)."""
    merged = _merge(dataclasses.asdict(cfg), overrides, "rig")
    return _from_dict(TwinConfig, merged, "conditions")


def _merge(base: dict[str, Any], over: dict[str, Any], where: str) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if k not in out:
            raise ValueError(f"{where}: unknown key {k!r} (known: {', '.join(out)})")
        out[k] = _merge(out[k], v, f"{where}.{k}") if isinstance(v, dict) and isinstance(out[k], dict) else v
    return out


def _draw(spec: Any, rng: np.random.Generator, where: str) -> Any:
    if isinstance(spec, dict) and set(spec) == {"uniform"}:
        lo, hi = (float(x) for x in spec["uniform"])
        if not lo <= hi:
            raise ValueError(f"{where}: uniform needs lo <= hi")
        return float(rng.uniform(lo, hi))
    if isinstance(spec, dict) and set(spec) == {"choice"}:
        options = list(spec["choice"])
        if not options:
            raise ValueError(f"{where}: choice needs at least one option")
        return options[int(rng.integers(len(options)))]
    if isinstance(spec, dict):
        return {k: _draw(v, rng, f"{where}.{k}") for k, v in spec.items()}
    return spec


def load_families(path: str | Path | None = None) -> dict[str, Family]:
    p = Path(path) if path is not None else CONDITIONS_YAML
    data = yaml.safe_load(p.read_text()) or {}
    fams = data.get("families")
    if not isinstance(fams, dict) or not fams:
        raise ValueError(f"{p}: expected a non-empty 'families' mapping")
    out: dict[str, Family] = {}
    for name, d in fams.items():
        d = dict(d or {})
        unknown = set(d) - {"description", "rig", "eye", "events"}
        if unknown:
            raise ValueError(f"{p}: family {name!r} has unknown keys {sorted(unknown)}")
        events = tuple(d.get("events") or ())
        for e in events:
            if e.get("kind") not in EVENT_KINDS:
                raise ValueError(
                    f"{p}: family {name!r}: event kind must be one of {EVENT_KINDS}, not {e.get('kind')!r}"
                )
        fam = Family(
            str(name), str(d.get("description", "")), dict(d.get("rig") or {}), str(d.get("eye", "trial")), events
        )
        sample(fam, 0, ("eye1",)).twin_config()  # refuse a family whose overrides the twin does not take
        out[str(name)] = fam
    return out


def sample(
    family: Family, seed: int, trial_eyes: tuple[str, ...] = ("eye1", "eye2", "eye3"), index: int = 0
) -> Conditions:
    """The conditions of one trial of ``family`` (``index``: the trial's place in the campaign)."""
    rng = np.random.default_rng([zlib.crc32(family.name.encode()), int(seed)])
    rig = _draw(family.rig, rng, family.name)
    if family.eye == "trial":
        eye = trial_eyes[index % len(trial_eyes)]
    elif family.eye == "unseen":
        eye = f"seed:{UNSEEN_EYE_SEED0 + int(rng.integers(0, 400_000))}"
    else:
        eye = family.eye
    events = []
    for e in family.events:
        drawn = _draw({k: v for k, v in e.items() if k != "kind"}, rng, f"{family.name}.events")
        at = float(drawn.pop("after_start_s", 0.0))
        events.append(Event(str(e["kind"]), at, {k: float(v) for k, v in drawn.items()}))
    return Conditions(family.name, eye, rig, tuple(events))
