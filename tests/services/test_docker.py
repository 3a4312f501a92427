"""The Docker deployment files: compose.yaml validated by the real Compose binary (PyPI
``compose-go``; no Docker engine needed), and every container command parsed by the same
``fe2dem`` CLI the tests run."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from micro_worker.service.transport import PASSWORD_ENV, USER_ENV
from services.cli import build_parser

DOCKER = Path(__file__).resolve().parents[2] / "docker"


def _compose_binary():
    found = shutil.which("docker-compose") or str(Path(sys.executable).parent / "docker-compose")
    return found if Path(found).exists() else None


@pytest.fixture(scope="module")
def config():
    binary = _compose_binary()
    if binary is None:
        pytest.fail(
            "the docker-compose binary (PyPI package compose-go, a dev dependency) is missing"
        )
    run = subprocess.run(
        [binary, "-f", str(DOCKER / "compose.yaml"), "config", "--format", "json"],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, PASSWORD_ENV: "a-test-password"},
    )
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout)


def test_compose_file_is_valid_and_complete(config):
    services = config["services"]
    assert set(services) == {"router", "api", "worker"}
    for name in ("api", "worker"):
        mounts = {v["target"]: v["source"] for v in services[name]["volumes"]}
        assert mounts["/store"] == "store"  # one shared store volume
        assert services[name]["depends_on"]["router"]["condition"] == "service_healthy"
    for name in services:
        assert services[name]["healthcheck"]["test"][0] == "CMD"
        assert services[name]["build"]["dockerfile"] == "docker/Dockerfile"
    assert "replicas" not in services["worker"].get("deploy", {})  # scaled by --scale worker=N
    for name in services:  # every zenoh session authenticates (the router listens on 0.0.0.0)
        env = services[name]["environment"]
        assert env[USER_ENV] == "fe2dem" and env[PASSWORD_ENV] == "a-test-password"


def test_compose_refuses_to_start_without_the_zenoh_password():
    binary = _compose_binary()
    env = {k: v for k, v in os.environ.items() if k != PASSWORD_ENV}
    run = subprocess.run(
        [binary, "-f", str(DOCKER / "compose.yaml"), "config"],
        capture_output=True, text=True, timeout=60, env=env,
    )  # fmt: skip
    # (compose-go's `config` exits 0 here, but renders nothing and names the variable)
    assert f"required variable {PASSWORD_ENV} is missing" in run.stderr and not run.stdout


def test_container_commands_are_fe2dem_commands(config):
    """The image's entry point is ``fe2dem``; each service's command must parse."""
    dockerfile = (DOCKER / "Dockerfile").read_text()
    assert 'ENTRYPOINT ["fe2dem"]' in dockerfile
    parser = build_parser()
    commands = {name: s["command"] for name, s in config["services"].items()}
    assert parser.parse_args(commands["router"]).command == "router"
    worker = parser.parse_args(commands["worker"])
    assert worker.command == "worker" and worker.connect == ["tcp/router:7447"]
    assert str(worker.store) == "/store"
    api = parser.parse_args(commands["api"])
    assert api.command == "api" and api.host == "0.0.0.0" and api.token_file is not None


def test_dockerfile_warms_the_numba_cache_with_a_real_function():
    from services.cluster import warm_numba_cache

    assert "warm_numba_cache()" in (DOCKER / "Dockerfile").read_text()
    warm_numba_cache()  # runs (and is what the image build runs)
