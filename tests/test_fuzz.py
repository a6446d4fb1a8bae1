"""The API fuzzed against its own ``/openapi.json``: schemathesis (its command line, which runs
its examples, coverage, fuzzing and stateful phases) against a real ``helixlab serve`` that
holds a finished run, so that ids taken from its answers reach real rows. No answer may be a
5xx, and every answer (status, media type, body, headers) must be the documented one. Then
every operation without a token, with a read token where it writes, and the schema itself.

The run is bounded and repeatable: a few generated cases per operation, deterministic
generation (no seed, no example database), a timeout per request and for the whole run.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest

from pipeline.calibration import cameras_from_metadata
from tests.pipeline.test_calibration import anipose_toml
from tests.service import API, helixlab, serve, synth

SCHEMATHESIS = Path(sys.executable).with_name("schemathesis")
#: the operations that need no token
PUBLIC = {f"{API}/health", f"{API}/schemas/metadata.json"}
MAX_EXAMPLES = 8
RUN_TIMEOUT_S = 300
# schema-valid requests the API refuses are fine: a stage's params, an anipose file or a ZIP
# have rules past what JSON Schema says (the refusal is still a documented 4xx with a detail)
EXCLUDED_CHECKS = "positive_data_acceptance"


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    """A server with a finished run and a calibration (whose id the token checks use: nothing
    lists calibrations for the fuzzer to find it); the limits out of the fuzzer's way."""
    root = tmp_path_factory.mktemp("fuzz")
    run = synth(root / "run", 17.0, 1.5, "--duration-s", "2")
    with serve(
        root / "data",
        HELIXLAB_RATE_LIMIT_PER_S="10000",
        HELIXLAB_RATE_LIMIT_BURST="100000",
        HELIXLAB_MAX_ACTIVE_JOBS_PER_TOKEN="1000",
    ) as server:
        posted = server.post_experiment(run)
        assert posted.status_code == 202, posted.text
        job = server.wait(posted.json()["job_id"])
        assert job["status"] == "succeeded", job
        cameras = cameras_from_metadata(json.loads((run / "metadata.json").read_text())["cameras"])
        calibration = server.client.post(
            "/calibrations/anipose", json={"anipose_toml": anipose_toml(cameras)}
        )
        assert calibration.status_code == 201, calibration.text
        ids = {
            "experiment_id": posted.json()["experiment_id"],
            "job_id": posted.json()["job_id"],
            "calibration_id": calibration.json()["calibration_id"],
        }
        yield server, ids


def operations(spec: dict) -> list[tuple[str, str]]:
    return [(method.upper(), path) for path, ops in spec["paths"].items() for method in ops]


def filled(path: str, ids: dict[str, str]) -> str:
    """A concrete path: real ids for the ids, a documented name elsewhere."""
    names = {"name": "final.stl", "fmt": "png"}
    return re.sub(r"\{(\w+)\}", lambda m: ids.get(m.group(1), names.get(m.group(1), "x")), path)


def template_of(url_path: str, templates: list[str]) -> str | None:
    for template in templates:
        pattern = re.sub(r"\\\{\w+\\\}", "[^/]+", re.escape(template))
        if re.fullmatch(pattern, url_path):
            return template
    return None


def test_schemathesis_finds_no_5xx_and_no_undocumented_answer(service, tmp_path):
    server, ids = service
    spec = httpx.get(server.url + "/openapi.json").json()
    har = tmp_path / "requests.har"
    args = [
        str(SCHEMATHESIS),
        "run",
        f"{server.url}/openapi.json",
        "--header",
        f"Authorization: Bearer {server.token}",
        "--checks",
        "all",
        "--exclude-checks",
        EXCLUDED_CHECKS,
        "--max-examples",
        str(MAX_EXAMPLES),
        "--generation-deterministic",  # which keeps no example database either
        # POST .../reproduce waits for its rerun by design, the figures and the record of both
        # runs included (tens of seconds on a loaded machine); the checks are for a request
        # that hangs, not for one that works
        "--request-timeout",
        "120",
        "--max-response-time",
        "120",
        "--workers",
        "1",
        "--no-color",
        "--report",
        "har",
        "--report-har-path",
        str(har),
    ]
    # run from an empty folder: no schemathesis.toml of anyone's may change the run
    result = subprocess.run(
        args, capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=tmp_path
    )
    assert result.returncode == 0, result.stdout[-20_000:] + result.stderr[-5_000:]
    generated = re.search(r"(\d+) generated", result.stdout)
    assert generated and int(generated.group(1)) >= 200, result.stdout[-3_000:]

    # what was sent, from the HAR: every operation, real rows reached, no 5xx slipped by
    entries = json.loads(har.read_text())["log"]["entries"]
    templates = sorted(spec["paths"], key=lambda t: t.count("{"))  # concrete paths first
    tried, reached = set(), set()
    for entry in entries:
        url_path = urlsplit(entry["request"]["url"]).path
        status = entry["response"]["status"]
        assert status < 500, (entry["request"]["method"], url_path, status)
        template = template_of(url_path, templates)
        tried.add((entry["request"]["method"], template))
        if 200 <= status < 300 and any(v in url_path for v in ids.values()):
            reached.add(template)
    assert set(operations(spec)) <= tried, set(operations(spec)) - tried
    # the stored run's rows answered (its id found in GET /experiments), not only 404s for
    # made-up ids; nothing lists calibrations, so no generated id finds the stored one
    for template in (
        f"{API}/experiments/{{experiment_id}}",
        f"{API}/experiments/{{experiment_id}}/track",
        f"{API}/experiments/{{experiment_id}}/fit",
        f"{API}/experiments/{{experiment_id}}/meshes/{{name}}",
    ):
        assert template in reached, sorted(reached)


def test_every_route_but_the_public_ones_is_401_without_a_token(service):
    server, ids = service
    spec = httpx.get(server.url + "/openapi.json").json()
    assert spec["paths"], spec
    with httpx.Client(base_url=server.url, timeout=60) as anonymous:
        for method, path in operations(spec):
            url = filled(path, ids)
            for headers in (
                {},
                {"Authorization": "Bearer hlx_not-a-token"},
                {"Authorization": "Basic eDp5"},
            ):
                response = anonymous.request(method, url, headers=headers)
                if path in PUBLIC:
                    assert response.status_code == 200, response.text
                    continue
                assert response.status_code == 401, (method, url, headers, response.text)
                assert response.headers["content-type"] == "application/json"
                assert response.json()["detail"], response.text


def test_a_read_token_may_not_write(service):
    server, ids = service
    spec = httpx.get(server.url + "/openapi.json").json()
    reader = helixlab("token", "create", "--scope", "read", env=server.env).stdout.strip()
    with httpx.Client(
        base_url=server.url, timeout=60, headers={"Authorization": f"Bearer {reader}"}
    ) as client:
        for method, path in operations(spec):
            if method != "POST":
                continue
            response = client.post(filled(path, ids))
            assert response.status_code == 403, (path, response.text)
            assert "write token" in response.json()["detail"]


def test_the_schema_documents_every_refusal_as_json_detail(service):
    server, _ = service
    spec = httpx.get(server.url + "/openapi.json").json()
    error = {"$ref": "#/components/schemas/ErrorOut"}
    for method, path in operations(spec):
        responses = spec["paths"][path][method.lower()]["responses"]
        if path in PUBLIC:
            assert set(responses) <= {"200", "503"}, (path, sorted(responses))
            continue
        # every route with a token: no token, too many requests, a bad parameter
        assert {"401", "422", "429"} <= set(responses), (method, path, sorted(responses))
        if method == "POST":
            assert "403" in responses, (method, path)
        if "{" in path:
            assert "404" in responses, (method, path)
        for status, response in responses.items():
            if status.startswith(("4", "5")):
                schema = response["content"]["application/json"]["schema"]
                assert schema == error, (method, path, status, schema)
    # FastAPI's default 422 body (a list of errors) is documented nowhere: ours is a string
    assert "HTTPValidationError" not in spec["components"]["schemas"]
    # the web page and its files are not API operations
    assert all(path.startswith(f"{API}/") for path in spec["paths"]), sorted(spec["paths"])
