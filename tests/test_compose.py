"""docker-compose.yml and the Dockerfile stay in step with the settings (docker cannot run on
the machines this is developed on, so reading the files is the check there is)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from sqlalchemy.engine import make_url

from services.settings import Settings

yaml = pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parents[1]
SCALE_OUT = {"DATABASE_URL", "REDIS_URL", "HELIXLAB_BLOB_DIR"}


@pytest.fixture(scope="module")
def services() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]


def setting_names() -> set[str]:
    """Every environment variable the settings read."""
    prefix = Settings.model_config["env_prefix"]
    return {
        str(field.validation_alias or prefix + name).upper()
        for name, field in Settings.model_fields.items()
    }


def test_the_helixlab_containers_set_the_settings_by_their_names(services: dict) -> None:
    assert SCALE_OUT <= setting_names()
    for name in ("migrate", "api", "worker"):
        environment = services[name]["environment"]
        assert set(environment) <= setting_names(), name  # a misspelt name is silently unused
        assert SCALE_OUT <= set(environment), name
    assert services["api"]["environment"] == services["worker"]["environment"]


def test_the_database_is_the_postgres_service(services: dict) -> None:
    url = make_url(services["api"]["environment"]["DATABASE_URL"])
    postgres = services["postgres"]["environment"]
    assert url.drivername == "postgresql+psycopg"
    assert (url.host, url.username, url.database) == (
        "postgres",
        postgres["POSTGRES_USER"],
        postgres["POSTGRES_DB"],
    )
    assert services["api"]["environment"]["REDIS_URL"].startswith("redis://redis:")


def test_api_and_workers_share_the_blob_volume(services: dict) -> None:
    blob_dir = services["api"]["environment"]["HELIXLAB_BLOB_DIR"]
    for name in ("api", "worker"):
        mounts = [v.split(":")[:2] for v in services[name]["volumes"]]
        assert ["blobs", blob_dir] in mounts, name


def test_two_workers_after_the_migration(services: dict) -> None:
    assert services["worker"]["deploy"]["replicas"] == 2
    assert services["worker"]["command"] == ["helixlab", "worker"]
    assert services["migrate"]["command"] == ["helixlab", "migrate"]
    for name in ("api", "worker"):
        depends = services[name]["depends_on"]
        assert depends["migrate"]["condition"] == "service_completed_successfully", name
        assert depends["postgres"]["condition"] == "service_healthy", name
        assert depends["redis"]["condition"] == "service_healthy", name


def test_the_image_serves_the_api_without_a_worker() -> None:
    lines = (ROOT / "Dockerfile").read_text().splitlines()
    cmd = json.loads(next(line for line in lines if line.startswith("CMD "))[4:])
    assert cmd[:2] == ["helixlab", "serve"]
    assert "--no-worker" in cmd
    assert cmd[cmd.index("--host") + 1] == "0.0.0.0"
    assert "EXPOSE 8000" in lines
    assert any(line.startswith("USER ") and line != "USER root" for line in lines)
