"""Every entry point that takes a person's input rejects bad values, says what is wrong, changes nothing.

Covered without the running stack: settings files and ``EYESURG_*`` variables (every service's
settings class), galvo calibration files (``load_and_assess``, which the OCT service calls at
start and on every reload), and command-line options (``eyesurg ...``).  The rule for each:
no traceback and no exception other than the entry point's own error type, a message naming
the problem, a non-zero exit status for commands, and nothing written or started.

Gaps found are ``xfail(strict=True)`` with the reproduction in the reason; they become failures
(remove the mark) when fixed.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from services.gateway.settings import GatewaySettings
from services.inference.service import InferenceSettings
from services.oct.calibration import calibrate, load_and_assess
from services.oct.settings import OctSettings
from services.robot.service import RobotServiceSettings
from shared.settings import ServiceSettings, SettingsError, load_settings

ROOT = Path(__file__).resolve().parents[2]
SETTINGS = (ServiceSettings, RobotServiceSettings, OctSettings, GatewaySettings, InferenceSettings)
IDS = [c.__name__ for c in SETTINGS]


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch):
    for k in list(os.environ):
        if k.startswith("EYESURG_"):
            monkeypatch.delenv(k)


def _load(cls, tmp_path: Path, text: str | bytes):
    p = tmp_path / "settings.yaml"
    p.write_bytes(text.encode() if isinstance(text, str) else text)
    return load_settings(cls, p)


# ---- settings files ---------------------------------------------------------------------------


@pytest.mark.parametrize("cls", SETTINGS, ids=IDS)
@pytest.mark.parametrize(
    "text,needle",
    [
        ("seed: [1, 2", "not valid YAML"),
        ("- a\n- b\n", "mapping"),
        ("sede: 3\n", "sede"),
        ("seed: three\n", "seed"),
        ("rig: 'rig 0/x'\n", "rig"),
        ("zenoh: {mode: server}\n", "zenoh.mode"),
        ("zenoh: {connect: ['127.0.0.1:7447']}\n", "zenoh.connect"),
        ("zenoh: {lisen: []}\n", "zenoh.lisen"),
        ("status_period_s: 0\n", "status_period_s"),
        ("status_period_s: .nan\n", "status_period_s"),
    ],
)
def test_bad_settings_files_name_the_field(cls, tmp_path, text, needle):
    with pytest.raises(SettingsError) as e:
        _load(cls, tmp_path, text)
    assert needle in str(e.value) and "settings" in str(e.value)


def test_missing_settings_file(tmp_path):
    with pytest.raises(SettingsError, match="does not exist"):
        load_settings(ServiceSettings, tmp_path / "nope.yaml")


def test_binary_settings_file(tmp_path):
    with pytest.raises(SettingsError):
        _load(ServiceSettings, tmp_path, b"\xff\xfe\x00seed: 1")


def test_bad_environment_variable(tmp_path, monkeypatch):
    monkeypatch.setenv("EYESURG_ZENOH__CONNECT", "notjson")
    with pytest.raises(SettingsError, match="zenoh"):
        _load(ServiceSettings, tmp_path, "seed: 1\n")


def test_bad_log_level(tmp_path):
    with pytest.raises(SettingsError, match="log_level"):
        _load(ServiceSettings, tmp_path, "log_level: LOUD\n")


def _float_leaves(model: type[BaseModel], prefix: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], bool]]:
    """(path, is a pair) of every float field, nested models included."""
    out = []
    for name, f in model.model_fields.items():
        ann = f.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out += _float_leaves(ann, prefix + (name,))
        elif ann is float:
            out.append((prefix + (name,), False))
        elif "tuple[float, float]" in str(ann):
            out.append((prefix + (name,), True))
    return out


def _nonfinite_cases():
    for cls in SETTINGS[1:]:
        for path, pair in _float_leaves(cls):
            yield pytest.param(cls, path, pair, id=".".join((cls.__name__, *path)))


@pytest.mark.parametrize("cls,path,pair", list(_nonfinite_cases()))
def test_float_settings_reject_nan_and_infinity(cls, path, pair, tmp_path):
    for bad in (".nan", ".inf", "-.inf"):
        value = f"[{bad}, 1.0]" if pair else bad
        text = ""
        for depth, key in enumerate(path):
            text += "  " * depth + f"{key}:" + (f" {value}\n" if depth == len(path) - 1 else "\n")
        with pytest.raises(SettingsError) as e:
            _load(cls, tmp_path, text)
        assert path[-1] in str(e.value)


# ---- calibration files -------------------------------------------------------------------------


def _good_calibration(tmp_path: Path) -> tuple[Path, dict]:
    V = np.array([[x, y] for x in np.linspace(-1, 1, 4) for y in np.linspace(-1, 1, 4)])
    R = np.array([[100.0, 5.0], [-3.0, 90.0]])
    cal = calibrate(V, V @ R.T + [320.0, 240.0], "rig0", time.time())
    p = cal.save(tmp_path / "galvo_rig0.json")
    assert load_and_assess(p, "rig0", time.time(), 3600).status == "ok"
    return p, json.loads(p.read_text())


def _assess_text(p: Path, text: str | bytes):
    p.write_bytes(text.encode() if isinstance(text, str) else text)
    return load_and_assess(p, "rig0", time.time(), 3600)


def _with(d: dict, **kw) -> str:
    return json.dumps({**d, **kw})


@pytest.mark.parametrize(
    "case",
    [
        "empty",
        "truncated",
        "not_json",
        "list",
        "wrong_format",
        "wrong_version",
        "missing_R",
        "R_3x3",
        "R_ragged",
        "R_nan",
        "R_inf",
        "R_singular",
        "R_near_singular",
        "R_text",
        "T_3",
        "points_not_list",
        "point_missing_v",
        "notes_list",
        "created_text",
        "future",
    ],
)
def test_bad_calibration_files_are_not_usable(tmp_path, case):
    p, d = _good_calibration(tmp_path)
    text = {
        "empty": "",
        "truncated": p.read_text()[:40],
        "not_json": "R = [[1, 0], [0, 1]]",
        "list": "[1, 2]",
        "wrong_format": _with(d, format="something-else"),
        "wrong_version": _with(d, version=2),
        "missing_R": json.dumps({k: v for k, v in d.items() if k != "R"}),
        "R_3x3": _with(d, R=np.eye(3).tolist()),
        "R_ragged": _with(d, R=[[1, 0], [0]]),
        "R_nan": _with(d, R=[[math.nan, 0], [0, 1]]),
        "R_inf": _with(d, T=[math.inf, 0]),
        "R_singular": _with(d, R=[[1, 2], [2, 4]]),
        "R_near_singular": _with(d, R=[[100, 0], [0, 1e-3]]),
        "R_text": _with(d, R="identity"),
        "T_3": _with(d, T=[1, 2, 3]),
        "points_not_list": _with(d, points=5),
        "point_missing_v": _with(d, points=[{"x_px": [0, 0], "residual_px": 0}]),
        "notes_list": _with(d, notes=[1]),
        "created_text": _with(d, created_unix="yesterday"),
        "future": _with(d, created_unix=time.time() + 86400),
    }[case]
    a = _assess_text(p, text)
    assert a.status in ("invalid", "stale"), a
    assert a.message and not a.usable


@pytest.mark.parametrize("text", [b"\xff\xfe\x00", b"[" * 100_000])
def test_undecodable_calibration_files_are_not_usable(tmp_path, text):
    p, _ = _good_calibration(tmp_path)
    assert _assess_text(p, text).status == "invalid"


@pytest.mark.parametrize("field", ["created_unix", "residual"])
def test_nan_in_calibration_metadata_is_not_usable(tmp_path, field):
    p, d = _good_calibration(tmp_path)
    if field == "created_unix":
        text = _with(d, created_unix=math.nan)
    else:
        text = _with(d, points=[dict(d["points"][0], residual_px=math.nan)] + d["points"][1:])
    assert _assess_text(p, text).status == "invalid"


_json = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**6), 10**6) | st.floats() | st.text(max_size=5),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=5), c, max_size=3),
    max_leaves=8,
)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow]
)
@given(data=st.data())
def test_mutated_calibration_files_never_raise_and_ok_means_sane(tmp_path, data):
    p, d = _good_calibration(tmp_path)
    key = data.draw(st.sampled_from(sorted(d)))
    d2 = dict(d)
    d2[key] = data.draw(_json)
    a = _assess_text(p, json.dumps(d2))
    if a.status == "ok":
        cal = a.calibration
        assert np.isfinite(cal.R).all() and np.isfinite(cal.T).all() and cal.R.shape == (2, 2)
        assert np.isfinite(cal.R_inv).all()


# ---- command-line options ----------------------------------------------------------------------


def _cli(*args: str, timeout: float = 120, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("EYESURG_")}
    return subprocess.run(
        [sys.executable, "-m", "eyesurg.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env
    )


def _refused(r: subprocess.CompletedProcess, needle: str) -> None:
    assert r.returncode != 0, r
    assert "Traceback" not in r.stderr, r.stderr
    assert needle in r.stderr, r.stderr


def test_cli_unknown_command():
    from eyesurg.cli import main

    assert main(["fly"]) == 2


def test_cli_service_with_bad_settings_exits_2_naming_the_field(tmp_path):
    bad = tmp_path / "robot.yaml"
    bad.write_text("logic: {mpc: {rate_hz: 5000}}\nrobot: {type: sim, colour: red}\n")
    r = _cli("robot", "--config", str(bad))
    _refused(r, "rate_hz")
    assert "robot.colour" in r.stderr and r.returncode == 2
    _refused(_cli("robot", "--config", str(tmp_path / "missing.yaml")), "does not exist")


def test_cli_argument_errors_are_usage_errors(tmp_path):
    from eyesurg.cli import main

    with pytest.raises(SystemExit) as e:
        main(["status", "--seconds", "soon"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(["replay"])
    assert e.value.code == 2


def test_cli_replay_refuses_a_missing_file_or_negative_speed(tmp_path, capsys):
    from shared.recording import replay_main

    assert replay_main([str(tmp_path / "none.mcap")]) == 2
    assert "does not exist" in capsys.readouterr().err
    f = tmp_path / "x.mcap"
    f.write_bytes(b"")
    assert replay_main([str(f), "--speed", "-1"]) == 2
    assert "--speed" in capsys.readouterr().err


def test_cli_replay_refuses_a_non_mcap_file(tmp_path):
    f = tmp_path / "garbage.mcap"
    f.write_bytes(b"garbage")
    _refused(_cli("replay", str(f), "--connect", "tcp/127.0.0.1:9"), "MCAP")


def test_cli_calibrate_validates_its_options(tmp_path):
    out = tmp_path / "cal.json"
    _refused(_cli("calibrate", "galvo", "--grid", "-3", "--dry-run", "--out", str(out)), "grid")
    assert not out.exists()
