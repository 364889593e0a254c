"""Key expressions and settings."""

from __future__ import annotations

import pytest

from shared import topics as tp
from shared.settings import ServiceSettings, SettingsError, load_settings


def test_key_scheme():
    assert tp.BSCAN.key("eyesurg", "rigA") == "eyesurg/rigA/oct/bscan"
    assert tp.topic_for_key("eyesurg/rigA/robot/state") is tp.ROBOT_STATE
    assert tp.topic_for_key("eyesurg/rigA/robot") is None
    assert len({t.id for t in tp.ALL_TOPICS}) == len(tp.ALL_TOPICS)


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "x y", "$"])
def test_key_chunks_are_checked(bad):
    with pytest.raises(ValueError):
        tp.BSCAN.key("eyesurg", bad)


def test_settings_from_file_and_env(tmp_path, monkeypatch):
    f = tmp_path / "s.yaml"
    f.write_text("rig: labA\nseed: 4\nzenoh:\n  mode: client\n  connect: ['tcp/10.1.2.3:7447']\n")
    s = load_settings(ServiceSettings, f)
    assert s.rig == "labA" and s.seed == 4 and s.zenoh.mode == "client"
    monkeypatch.setenv("EYESURG_SEED", "9")
    assert load_settings(ServiceSettings, f).seed == 9


def test_nested_env_overrides_one_leaf_of_a_file_section(tmp_path, monkeypatch):
    """What compose does: the host file names the router, EYESURG_ZENOH__CONNECT points elsewhere."""
    f = tmp_path / "s.yaml"
    f.write_text("zenoh:\n  mode: client\n  connect: ['tcp/zenohd:7447']\n  config_file: a.json5\n")
    monkeypatch.setenv("EYESURG_ZENOH__CONNECT", '["tls/10.0.0.2:7447"]')
    s = load_settings(ServiceSettings, f)
    assert s.zenoh.connect == ["tls/10.0.0.2:7447"]
    assert s.zenoh.mode == "client" and s.zenoh.config_file == "a.json5"  # the file's other leaves stay


@pytest.mark.parametrize(
    "text, field",
    [
        ("seed: notanumber\n", "seed"),
        ("zenoh:\n  mode: hub\n", "zenoh.mode"),
        ("zenoh:\n  connect: ['127.0.0.1:7447']\n", "zenoh.connect"),
        ("rig: 'a/b'\n", "rig"),
        ("colour: red\n", "colour"),
        ("status_period_s: -1\n", "status_period_s"),
    ],
)
def test_invalid_settings_name_the_field(tmp_path, text, field):
    f = tmp_path / "s.yaml"
    f.write_text(text)
    with pytest.raises(SettingsError) as e:
        load_settings(ServiceSettings, f)
    assert field in str(e.value)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(SettingsError, match="does not exist"):
        load_settings(ServiceSettings, tmp_path / "nope.yaml")
    f = tmp_path / "bad.yaml"
    f.write_text("a: [1, 2\n")
    with pytest.raises(SettingsError, match="YAML"):
        load_settings(ServiceSettings, f)
