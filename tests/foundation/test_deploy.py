"""The deployment files, validated without a Docker engine: compose structure and Zenoh configs."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
SERVICES = ("robot", "oct", "camera", "inference", "gateway")


def test_compose_has_router_and_services_with_health_and_restart():
    svcs = COMPOSE["services"]
    assert set(svcs) == {"zenohd", *SERVICES}
    assert svcs["zenohd"]["image"].startswith("eclipse/zenoh:")
    for name in ("zenohd", *SERVICES):
        s = svcs[name]
        assert s["restart"] == "unless-stopped", name
        assert "test" in s["healthcheck"], name
        assert s["profiles"] and "all" in s["profiles"], name


def test_each_lab_machine_has_a_profile_for_its_part():
    by_profile: dict[str, set[str]] = {}
    for name, s in COMPOSE["services"].items():
        for p in s["profiles"]:
            by_profile.setdefault(p, set()).add(name)
    assert by_profile["robot-host"] == {"zenohd", "robot"}
    assert by_profile["oct-host"] == {"oct", "camera"}
    assert by_profile["gpu-host"] == {"inference", "gateway"}


def test_inference_reserves_a_gpu():
    dev = COMPOSE["services"]["inference"]["deploy"]["resources"]["reservations"]["devices"][0]
    assert dev["capabilities"] == ["gpu"] and dev["driver"] == "nvidia"


def test_referenced_files_exist():
    for name in SERVICES:
        cmd = COMPOSE["services"][name]["command"]
        cfg = cmd[cmd.index("--config") + 1]
        assert (ROOT / cfg).is_file(), cfg
        host = yaml.safe_load((ROOT / cfg).read_text())
        zf = host["zenoh"].get("config_file")
        assert zf is None or (ROOT / zf).is_file(), zf
    assert (ROOT / COMPOSE["services"]["robot"]["build"]["dockerfile"]).is_file()


@pytest.mark.parametrize("path", sorted((ROOT / "deploy" / "zenoh").glob("*.json5")), ids=lambda p: p.name)
def test_zenoh_configs_are_accepted_by_zenoh(path):
    import zenoh

    conf = zenoh.Config.from_file(str(path))
    assert conf.get_json("mode") in ('"router"', '"client"', '"peer"')


@pytest.mark.parametrize("path", sorted((ROOT / "deploy" / "hosts").glob("*.yaml")), ids=lambda p: p.name)
def test_host_settings_files_are_valid_mappings(path):
    data = yaml.safe_load(path.read_text())
    assert isinstance(data, dict) and data["zenoh"]["mode"] == "client"


def test_tls_overlay_gives_every_service_its_own_identity_and_the_router_its_certificates():
    overlay = yaml.safe_load((ROOT / "deploy" / "compose.tls.yml").read_text())["services"]
    assert set(overlay) <= set(COMPOSE["services"])  # an overlay, not new services
    router = overlay["zenohd"]["volumes"]
    assert "./deploy/zenoh/tls/router.json5:/etc/zenoh/router.json5:ro" in router
    for f in ("ca.pem", "router.pem", "router.key"):
        assert any(v.endswith(f"/etc/zenoh/tls/{f}:ro") for v in router), f
    for name in SERVICES:
        s = overlay[name]
        cfg = s["environment"]["EYESURG_ZENOH__CONFIG_FILE"]
        assert cfg == f"deploy/zenoh/tls/{name}.json5" and (ROOT / cfg).is_file()
        assert "tls/" in s["environment"]["EYESURG_ZENOH__CONNECT"]
        assert "./deploy/zenoh/tls/certs:/app/deploy/zenoh/tls/certs:ro" in s["volumes"]
        assert "./calibration:/app/calibration" in s["volumes"]  # the base mounts survive the overlay
        text = (ROOT / cfg).read_text()
        assert f"deploy/zenoh/tls/certs/{name}.key" in text and "deploy/zenoh/tls/certs/ca.pem" in text
