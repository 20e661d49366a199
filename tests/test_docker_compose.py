"""docker-compose.yml: valid for Compose, and the services run what the docs promise
(docs/serving.md, docs/retraining.md, docs/scale-out.md).

No Docker engine is needed: ``config`` only parses and validates the file.
"""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest
import yaml

pytestmark = pytest.mark.slow

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMPOSE_FILE = os.path.join(REPO, "docker-compose.yml")


def compose_command() -> list[str] | None:
    """``docker-compose`` (Debian's package) or ``docker compose`` (the plugin), if present."""
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    if shutil.which("docker"):
        probe = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=60)
        if probe.returncode == 0:
            return ["docker", "compose"]
    return None


def run_compose(*args: str) -> subprocess.CompletedProcess:
    cmd = compose_command()
    if cmd is None:
        pytest.skip("neither docker-compose nor the docker compose plugin is installed")
    env = dict(os.environ, DRIVECAST_TOKEN="compose-test-token")  # serve's (the file needs one)
    return subprocess.run(
        [*cmd, "-f", COMPOSE_FILE, *args], capture_output=True, text=True, cwd=REPO, timeout=120,
        env=env,
    )  # fmt: skip


def test_compose_config_is_valid():
    proc = run_compose("config", "-q")
    assert proc.returncode == 0, proc.stderr


def test_compose_services_and_profiles():
    proc = run_compose("--profile", "flink", "--profile", "dask", "--profile", "s3", "config",
                       "--services")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert set(proc.stdout.split()) == {
        "etl", "serve", "scheduler",
        "etl-flink", "jobmanager", "taskmanager", "beam-worker", "jobserver",
        "dask-scheduler", "dask-worker", "etl-dask", "etl-dask-s3", "minio", "minio-bucket",
    }  # fmt: skip
    profiles = run_compose("config", "--profiles")
    assert profiles.returncode == 0, profiles.stderr
    assert sorted(profiles.stdout.split()) == ["dask", "flink", "s3"]


def test_services_run_the_documented_commands():
    with open(COMPOSE_FILE) as f:
        services = yaml.safe_load(f)["services"]
    assert services["etl"]["command"] == [
        "drivecast",
        "etl",
        "--input",
        "/data/input",
        "--store",
        "/data/store",
    ]
    assert "./data:/data" in services["etl"]["volumes"]
    flink = services["etl-flink"]["command"]
    assert flink[:6] == services["etl"]["command"]
    assert "--runner=PortableRunner" in flink and "--job_endpoint=jobserver:8099" in flink
    # etl and serve need no profile; the Flink cluster and its client need --profile flink.
    default = {"etl", "serve", "scheduler"}
    assert all("profiles" not in services[name] for name in default)
    flink = {"etl-flink", "jobmanager", "taskmanager", "beam-worker", "jobserver"}
    assert all(services[name]["profiles"] == ["flink"] for name in flink)
    assert services["jobmanager"]["image"] == services["taskmanager"]["image"] == "flink:1.19"
    assert services["jobserver"]["image"] == "apache/beam_flink1.19_job_server:2.78.0"
    assert os.path.exists(os.path.join(REPO, "Dockerfile"))


def test_serve_service_serves_the_champion_on_the_shared_volume():
    with open(COMPOSE_FILE) as f:
        serve = yaml.safe_load(f)["services"]["serve"]
    cmd = serve["command"]
    assert cmd[:2] == ["drivecast", "serve"] and "./data:/data" in serve["volumes"]
    args = dict(zip(cmd[2::2], cmd[3::2], strict=True))
    assert args == {"--store": "/data/store", "--models": "/data/models", "--model": "champion",
                    "--host": "0.0.0.0", "--port": "8000"}  # fmt: skip
    # Only the host's loopback, and a token it cannot start without (issue 21).
    assert serve["ports"] == ["127.0.0.1:8000:8000"]
    assert serve["environment"]["DRIVECAST_TOKEN"].startswith("${DRIVECAST_TOKEN:?")
    check = " ".join(serve["healthcheck"]["test"])
    assert "/readyz" in check and "'Bearer ' + os.environ['DRIVECAST_TOKEN']" in check


def test_scheduler_service_retrains_on_the_shared_volume():
    with open(COMPOSE_FILE) as f:
        services = yaml.safe_load(f)["services"]
    sched, serve = services["scheduler"], services["serve"]
    cmd = sched["command"]
    assert cmd[:2] == ["drivecast", "schedule"] and "--on-new-data" in cmd
    args = {a: b for a, b in zip(cmd, cmd[1:], strict=False) if a.startswith("--")}
    assert args["--models"] == "/data/models" and args["--store"] == "/data/store"
    assert args["--cron"] == "0 3 * * *"
    assert sched["volumes"] == serve["volumes"] == ["./data:/data"]  # the alias serve follows


def test_dask_services_run_the_cluster_and_the_etl_on_it():
    with open(COMPOSE_FILE) as f:
        services = yaml.safe_load(f)["services"]
    scheduler, worker = services["dask-scheduler"]["command"], services["dask-worker"]["command"]
    assert scheduler[:2] == ["dask", "scheduler"] and "8786" in scheduler
    assert worker[:3] == ["dask", "worker", "tcp://dask-scheduler:8786"]
    for name, store in (("etl-dask", "/data/store"), ("etl-dask-s3", "s3://drivecast/store")):
        cmd = services[name]["command"]
        args = dict(zip(cmd[2::2], cmd[3::2], strict=True))
        assert cmd[:2] == ["drivecast", "etl"] and args["--store"] == store
        assert args["--runner"] == "dask" and args["--dask-address"] == worker[2]
    # Workers write the S3 store themselves: they and the client get the same endpoint.
    endpoint = services["minio"]["ports"][0].split(":")[1]
    for name in ("dask-worker", "etl-dask-s3"):
        env = services[name]["environment"]
        assert env["AWS_ENDPOINT_URL"] == f"http://minio:{endpoint}"
    assert "mc mb" in services["minio-bucket"]["command"][0]
