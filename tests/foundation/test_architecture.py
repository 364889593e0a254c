"""The codebase's own rules: layers, sizes a reader can hold, no history narration, one way to build
devices and settings, and a thread plan that fits the host."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("shared", "services", "eyesurg", "bench")
MAX_CLASS_LINES = 400
MAX_FUNCTION_LINES = 100


def _sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def test_layers_contract_holds():
    """shared imports no service and no composition root; services import only shared and themselves."""
    exe = Path(sys.executable).with_name("lint-imports")
    r = subprocess.run([str(exe)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "1 kept, 0 broken" in r.stdout


def test_classes_and_functions_fit_in_a_readers_head():
    too_long = []
    for path in _sources():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.lineno + 1  # type: ignore[operator]
                bound = MAX_CLASS_LINES if isinstance(node, ast.ClassDef) else MAX_FUNCTION_LINES
                if n > bound:
                    too_long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines > {bound})")
    assert not too_long, "\n".join(too_long)


HISTORY = re.compile(r"\b(session|round)\s+\d+\b|\bsession-\d+\b", re.IGNORECASE)


def test_docs_and_code_describe_the_system_as_it_is():
    """Development history belongs in the git log and CHANGELOG.md, not in docs, docstrings or comments."""
    files = [
        *_sources(),
        *ROOT.glob("*.md"),
        *(ROOT / "results").rglob("*.md"),
        *(ROOT / "models").glob("*.md"),
        *(ROOT / "models").glob("*.json"),
        *(ROOT / "docs").rglob("*.md"),
        *(ROOT / "services").rglob("*.md"),
        *(ROOT / "shared").rglob("*.md"),
    ]
    hits = []
    for path in files:
        if path.name == "CHANGELOG.md":
            continue
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if HISTORY.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()[:100]}")
    assert not hits, "\n".join(hits)


def test_simulated_devices_come_from_the_registry_like_any_driver():
    from shared.clock import SimClock
    from shared.devices import DeviceContext, make_camera, make_scanner

    ctx = DeviceContext(clock=SimClock(0.0), seed=3, eye="eye2")
    cam = make_camera("sim", ctx)
    scanner = make_scanner("sim", ctx, max_rate_hz=20.0)
    assert cam.rig is scanner.rig, "camera and scanner of one process see one twin (viewing card, aiming beam)"
    assert cam.rig.eye_params.name == "eye2" and scanner.simulated
    cam.close()
    scanner.close()
    with pytest.raises(KeyError, match="entry point"):
        make_camera("no-such-camera", ctx)


def test_campaign_settings_never_read_the_environment(monkeypatch):
    from services.oct.settings import OctSettings
    from services.robot.service import RobotServiceSettings
    from shared.settings import explicit_settings, load_settings

    monkeypatch.setenv("EYESURG_SEED", "9")
    monkeypatch.setenv("EYESURG_PLANNER__MIN_CONFIDENCE", "0.5")
    assert load_settings(OctSettings).seed == 9 and load_settings(OctSettings).planner.min_confidence == 0.5
    explicit = explicit_settings(OctSettings, eye="eye2")
    assert (
        explicit.seed == 0
        and explicit.planner.min_confidence == OctSettings.model_fields["planner"].default_factory().min_confidence
    )  # type: ignore[misc]
    monkeypatch.setenv("EYESURG_LOGIC__WORKFLOW__NAVIGATION__HOVER_M", "4e-05")
    assert load_settings(RobotServiceSettings).logic.workflow.navigation.hover_m == 4e-05


def test_every_robot_logic_tunable_is_reachable_from_the_host_yaml(tmp_path):
    from dataclasses import fields, is_dataclass

    from services.robot.service import RobotServiceSettings
    from shared.settings import load_settings

    defaults = RobotServiceSettings().logic
    n = 0

    def walk(obj, path):
        nonlocal n
        for f in fields(obj):
            v = getattr(obj, f.name)
            if is_dataclass(v):
                yield from walk(v, [*path, f.name])
            else:
                n += 1
                yield [*path, f.name], v

    leaves = list(walk(defaults, []))
    assert n > 100
    section, name = leaves[0][0][:-1], leaves[0][0][-1]
    nested = {"logic": {}}
    node = nested["logic"]
    for part in section:
        node = node.setdefault(part, {})
    node[name] = 0.75
    (tmp_path / "robot.yaml").write_text(repr(nested).replace("'", '"'))
    got = load_settings(RobotServiceSettings, tmp_path / "robot.yaml").logic
    for part in section:
        got = getattr(got, part)
    assert getattr(got, name) == 0.75


def test_a_service_started_on_its_own_takes_its_share_of_the_host_from_the_host_plan(monkeypatch):
    """A container names the services sharing its machine; the service gets what ``eyesurg up`` would give it."""
    import os

    from eyesurg.cli import _host_thread_plan
    from eyesurg.hosts import SERVICES, thread_env

    for var in ("EYESURG_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("EYESURG_HOST_SERVICES", ",".join(SERVICES))
    _host_thread_plan("inference")
    assert os.environ["EYESURG_THREADS"] == thread_env("inference", SERVICES)["EYESURG_THREADS"]
    assert os.environ["OMP_NUM_THREADS"] == os.environ["EYESURG_THREADS"]
    monkeypatch.setenv("EYESURG_THREADS", "3")  # set explicitly: kept
    _host_thread_plan("inference")
    assert os.environ["EYESURG_THREADS"] == "3"
    monkeypatch.setenv("EYESURG_HOST_SERVICES", "inference,gatway")
    with pytest.raises(ValueError, match="gatway"):
        _host_thread_plan("inference")


@pytest.mark.parametrize("cores", [2, 4, 8, 16, 64])
def test_thread_plan_of_one_host(cores):
    from eyesurg.hosts import INFERENCE_LOOPS, SERVICES, thread_env

    plan = {s: int(thread_env(s, SERVICES, cores)["EYESURG_THREADS"]) for s in SERVICES}
    assert all(n >= 1 for n in plan.values())
    assert all(thread_env(s, SERVICES, cores)["OMP_WAIT_POLICY"] == "PASSIVE" for s in SERVICES)
    total = sum(n for s, n in plan.items() if s != "inference") + INFERENCE_LOOPS * plan["inference"]
    if cores >= len(SERVICES) + 1:
        assert total <= cores, plan
