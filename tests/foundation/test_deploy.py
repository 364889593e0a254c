"""The deployment files, validated without a Docker engine: compose structure, overlays and Zenoh configs."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
SERVICES = ("robot", "oct", "camera", "inference", "gateway")
VERSION = re.search(r'^version = "(.+)"', (ROOT / "pyproject.toml").read_text(), re.M).group(1)  # type: ignore[union-attr]


def _overlay(name: str) -> dict:
    return yaml.safe_load((ROOT / "deploy" / name).read_text())["services"]


def test_compose_runs_router_init_and_services_from_the_project_image_only():
    svcs = COMPOSE["services"]
    assert set(svcs) == {"init", "router", *SERVICES}
    for name, s in svcs.items():
        assert s["image"] == f"eyesurg:${{EYESURG_TAG:-{VERSION}}}", name  # this version, never a registry's
        assert s["pull_policy"] == "never", name
        assert "all" in s["profiles"], name
    assert svcs["router"]["command"][:1] == ["router"]
    assert svcs["init"]["restart"] == "no" and svcs["init"]["healthcheck"] == {"disable": True}
    for name in ("router", *SERVICES):
        assert svcs[name]["restart"] == "unless-stopped", name
        assert svcs[name]["healthcheck"]["test"] == ["CMD", "eyesurg", "health", name], name
    # With no --profile, `docker compose up` starts everything (.env); a --profile replaces it.
    assert "COMPOSE_PROFILES=all" in (ROOT / ".env").read_text().splitlines()


def test_one_machine_shares_the_routers_memory_for_large_messages():
    """A bare `docker compose up` adds the shared-memory overlay: every service's session in the router's IPC
    namespace with shared memory on (through the router's TCP links the frames took a core of 2)."""
    assert "COMPOSE_FILE=docker-compose.yml:deploy/compose.shm.yml" in (ROOT / ".env").read_text().splitlines()
    shm = _overlay("compose.shm.yml")
    assert set(shm) == {"router", *SERVICES} and shm["router"]["ipc"] == "shareable"
    for name in SERVICES:
        assert shm[name]["ipc"] == "service:router", name
        assert shm[name]["environment"]["EYESURG_ZENOH__SHARED_MEMORY"] == "true", name
    env = dict(COMPOSE["x-env"])
    assert env["EYESURG_HOST_SERVICES"].endswith(",".join(SERVICES) + "}")


def test_each_lab_machine_has_a_profile_for_its_part():
    by_profile: dict[str, set[str]] = {}
    for name, s in COMPOSE["services"].items():
        for p in s["profiles"]:
            by_profile.setdefault(p, set()).add(name)
    assert by_profile["robot-host"] == {"init", "router", "robot"}
    assert by_profile["oct-host"] == {"oct", "camera"}
    assert by_profile["gpu-host"] == {"inference", "gateway"}
    assert by_profile["all"] == set(COMPOSE["services"])


def test_access_control_is_on_by_default_each_container_with_only_its_own_identity():
    svcs = COMPOSE["services"]
    router = svcs["router"]
    assert router["command"][router["command"].index("--config") + 1] == "/run/eyesurg/router.json5"
    assert router["volumes"] == ["id-router:/run/eyesurg:ro"]
    for name in SERVICES:
        s = svcs[name]
        env = s["environment"]
        assert env["EYESURG_ZENOH__CONFIG_FILE"] == f"/run/eyesurg/{name}.json5", name
        assert env["EYESURG_ZENOH__MODE"] == "client", name  # every message passes the router's checks
        ids = [v for v in s["volumes"] if v.startswith("id-")]
        assert ids == [f"id-{name}:/run/eyesurg:ro"], f"{name} mounts {ids}"
        assert s["depends_on"]["init"]["condition"] == "service_completed_successfully"
        assert s["depends_on"]["router"]["condition"] == "service_healthy"
    assert svcs["gateway"]["environment"]["EYESURG_OPERATOR_TOKEN_FILE"] == "/run/eyesurg/operator-token"
    # The init fills every identity volume, each under its own name (eyesurg.access.DEPLOYMENT).
    from eyesurg import access

    assert sorted(svcs["init"]["volumes"]) == sorted(f"id-{b}:/secrets/{b}" for b in access.DEPLOYMENT)
    assert set(COMPOSE["volumes"]) >= {f"id-{b}" for b in access.DEPLOYMENT}


def test_calibration_and_cpu_path_persist_in_volumes_and_cpu_is_the_default():
    svcs = COMPOSE["services"]
    assert "calibration:/app/calibration" in svcs["oct"]["volumes"]
    assert any(v.startswith("cache:") for v in svcs["inference"]["volumes"])
    assert "deploy" not in svcs["inference"]  # no GPU reservation unless the overlay asks for one


def test_gpu_overlay_reserves_a_gpu_for_inference_with_the_cuda_image():
    gpu = _overlay("compose.gpu.yml")
    assert set(gpu) == {"inference"}
    dev = gpu["inference"]["deploy"]["resources"]["reservations"]["devices"][0]
    assert dev["capabilities"] == ["gpu"] and dev["driver"] == "nvidia"
    assert gpu["inference"]["image"].endswith("-cu128}")


def test_the_robot_asks_for_real_time_scheduling_and_the_realtime_overlay_gives_it_a_budget():
    import yaml

    from services.robot.service import RobotServiceSettings
    from shared.settings import load_settings

    robot = COMPOSE["services"]["robot"]
    assert robot["cap_add"] == ["SYS_NICE"]
    host = robot["command"][robot["command"].index("--config") + 1]
    assert load_settings(RobotServiceSettings, ROOT / host).realtime_priority > 0
    rt = _overlay("compose.realtime.yml")
    assert set(rt) == {"robot"} and 0 < rt["robot"]["cpu_rt_runtime"] < 950000
    assert yaml.safe_load((ROOT / host).read_text())["realtime_priority"] == 10


def test_open_overlay_drops_access_control_everywhere():
    import zenoh

    open_ = _overlay("compose.open.yml")
    assert set(open_) == {"router", *SERVICES}
    cmd = open_["router"]["command"]
    router_conf = zenoh.Config.from_file(str(ROOT / cmd[cmd.index("--config") + 1]))
    assert router_conf.get_json("access_control/enabled") == "false"
    for name, s in open_.items():
        cfg = s["environment"]["EYESURG_ZENOH__CONFIG_FILE"]
        assert (ROOT / cfg).is_file() and "usrpwd" not in (ROOT / cfg).read_text(), name
    assert open_["gateway"]["environment"]["EYESURG_OPERATOR_TOKEN_FILE"] == ""


def test_referenced_files_exist():
    for name in SERVICES:
        cmd = COMPOSE["services"][name]["command"]
        cfg = cmd[cmd.index("--config") + 1]
        assert (ROOT / cfg).is_file(), cfg
        host = yaml.safe_load((ROOT / cfg).read_text())
        zf = host["zenoh"].get("config_file")
        assert zf is None or (ROOT / zf).is_file(), zf
    assert (ROOT / "deploy" / "Dockerfile").is_file()
    for script in ("build-images.sh", "entrypoint.sh", "identities.sh"):
        assert os.access(ROOT / "deploy" / script, os.X_OK), script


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
    overlay = _overlay("compose.tls.yml")
    assert set(overlay) <= set(COMPOSE["services"])  # an overlay, not new services
    router = overlay["router"]
    assert router["command"][router["command"].index("--config") + 1] == "deploy/zenoh/tls/router.json5"
    for f in ("ca.pem", "router.pem", "router.key"):
        assert any(v.endswith(f"/etc/zenoh/tls/{f}:ro") for v in router["volumes"]), f
    for name in SERVICES:
        s = overlay[name]
        cfg = s["environment"]["EYESURG_ZENOH__CONFIG_FILE"]
        assert cfg == f"deploy/zenoh/tls/{name}.json5" and (ROOT / cfg).is_file()
        assert "tls/" in s["environment"]["EYESURG_ZENOH__CONNECT"]
        assert "./deploy/zenoh/tls/certs:/app/deploy/zenoh/tls/certs:ro" in s["volumes"]
        text = (ROOT / cfg).read_text()
        assert f"deploy/zenoh/tls/certs/{name}.key" in text and "deploy/zenoh/tls/certs/ca.pem" in text


def test_compose_helper_reads_both_forms_of_compose_ps_and_the_files_of_a_bare_up():
    from eyesurg.compose import COMPOSE_FILE, ComposeProject, dotenv, parse_health

    lines = '{"Service": "router", "State": "running", "Health": "healthy"}\n{"Service": "robot", "State": "exited"}\n'
    listed = '[{"Service": "router", "State": "running", "Health": "starting"}]'
    assert parse_health(lines) == {"router": "healthy", "robot": "exited"}
    assert parse_health(listed) == {"router": "starting"}
    files = dotenv("COMPOSE_FILE").split(":")
    assert files[0] == COMPOSE_FILE
    project = ComposeProject("p", files[1:], profile="robot-host", ZENOH_PUBLISH="7447")
    assert project.files[1::2] == [str(ROOT / f) for f in files]
    assert project.env["COMPOSE_PROFILES"] == "robot-host" and project.env["ZENOH_PUBLISH"] == "7447"
