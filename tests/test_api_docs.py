"""The API documents itself: Swagger UI at ``/docs`` and Redoc at ``/redoc`` from the
service's own files (driven offline in Debian's headless Chromium), a description on every
field and parameter of ``/openapi.json``, and the upload's metadata as a JSON Schema that the
metadata ``helixlab synth`` writes validates against."""

from __future__ import annotations

import json
import re
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import jsonschema_rs
import pytest
import yaml

from api.routes import web
from services.metadata import EXAMPLES, parse_metadata
from tests.service import API, serve, synth
from tests.test_web import CHROMIUM, CHROMIUM_ARGS, required

SCHEMA = f"{API}/schemas/metadata.json"
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with serve(tmp_path_factory.mktemp("docs") / "data", worker=False) as running:
        yield running


@pytest.fixture(scope="module")
def spec(server) -> dict:
    return httpx.get(server.url + "/openapi.json").json()


def undescribed(schema: object, where: str) -> list[str]:
    """The properties under ``schema`` (nested objects, arrays, unions too) that have no
    description, as dotted paths."""
    if not isinstance(schema, dict):
        return []
    missing = []
    for name, prop in (schema.get("properties") or {}).items():
        if not (isinstance(prop, dict) and prop.get("description", "").strip()):
            missing.append(f"{where}.{name}")
        missing += undescribed(prop, f"{where}.{name}")
    for key in ("items", "additionalProperties"):
        missing += undescribed(schema.get(key), f"{where}[]")
    for key in ("anyOf", "allOf", "oneOf", "prefixItems"):
        for sub in schema.get(key) or []:
            missing += undescribed(sub, where)
    for name, sub in (schema.get("$defs") or {}).items():
        missing += undescribed(sub, name)
    return missing


def test_undescribed_finds_what_it_should():
    schema = {
        "properties": {
            "a": {"type": "number", "description": "mm"},
            "b": {"type": "object", "properties": {"c": {"type": "string"}}},
        },
        "$defs": {"D": {"properties": {"e": {"anyOf": [{"properties": {"f": {}}}]}}}},
    }
    assert undescribed(schema, "S") == ["S.b", "S.b.c", "D.e", "D.e.f"]


def test_every_field_and_parameter_is_described(server, spec):
    missing = []
    for name, schema in spec["components"]["schemas"].items():
        missing += undescribed(schema, name)
    parameters = 0
    for path, operations in spec["paths"].items():
        for method, operation in operations.items():
            assert operation.get("summary") and operation.get("description"), (method, path)
            for parameter in operation.get("parameters", []):
                parameters += 1
                if not parameter.get("description", "").strip():
                    missing.append(f"{method.upper()} {path} ?{parameter['name']}")
            for content in operation.get("requestBody", {}).get("content", {}).values():
                missing += undescribed(content.get("schema"), f"{method.upper()} {path} body")
    metadata = httpx.get(server.url + SCHEMA).json()
    missing += undescribed(metadata, "metadata")
    assert not missing, "\n".join(missing)
    # the walk saw the API's models and parameters
    assert len(spec["components"]["schemas"]) > 20 and parameters > 30


def test_the_metadata_schema_needs_no_token_and_has_valid_examples(server):
    response = httpx.get(server.url + SCHEMA)
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/schema+json"
    schema = response.json()
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert {"actuator", "voltage_v", "cameras", "calibration_id", "base_points_px"} <= set(
        schema["properties"]
    )
    validator = jsonschema_rs.validator_for(schema)
    examples = schema["examples"]
    assert examples == [json.loads(json.dumps(e)) for e in EXAMPLES]
    assert [("cameras" in e, "calibration_id" in e, "base_points_px" in e) for e in examples] == [
        (True, False, False),
        (False, True, True),
    ]
    for example in examples:
        validator.validate(example)
        parse_metadata(json.dumps(example))  # and the service takes it
    # the schema refuses what the service refuses, field by field
    bad = json.loads(json.dumps(examples[0]))
    bad["voltage_v"] = -1
    assert not validator.is_valid(bad)
    bad = json.loads(json.dumps(examples[1]))
    bad["tracking"]["method"] = "magic"
    assert not validator.is_valid(bad)


def test_synthetic_metadata_validates_against_the_schema(server, tmp_path):
    # markerless: its metadata has initial_tip_px besides what a marker run's has
    short = ("--duration-s", "1.2", "--fps", "10", "--size", "320x240")
    folder = synth(tmp_path / "run", 8.5, 1.0, "--method", "markerless", *short)
    metadata = json.loads((folder / "metadata.json").read_text())
    schema = httpx.get(server.url + SCHEMA).json()
    jsonschema_rs.validator_for(schema).validate(metadata)


# -- /docs and /redoc, in a browser, offline -------------------------------------------------


@pytest.fixture(scope="module")
def page(server):
    """A Chromium page that records every request it makes."""
    required(str(CHROMIUM), CHROMIUM.exists())
    required("the built vendor folder (tools/web/build.py)", web.vendor_missing() is None)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(
            executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True
        )
        try:
            page = chromium.new_page()
            page.set_default_timeout(60_000)
            page.requests, page.blocked, page.problems = [], [], []
            page.on("request", lambda r: page.requests.append(r.url))
            # what the page's Content-Security-Policy stopped before it left the browser
            page.on(
                "requestfailed",
                lambda r: "csp" in (r.failure or "").lower() and page.blocked.append(r.url),
            )
            page.on("pageerror", lambda e: page.problems.append(str(e)))
            yield page
        finally:
            chromium.close()


def elsewhere(server, page) -> list[str]:
    """The URLs the page asked of another host and the browser did not block."""
    own = urlsplit(server.url).netloc
    for _ in range(50):  # a blocked request's failure follows its request event
        left = [
            url
            for url in page.requests
            if not url.startswith("data:")
            and urlsplit(url.removeprefix("blob:")).netloc != own
            and url not in page.blocked
        ]
        if not left:
            break
        page.wait_for_timeout(100)
    return left


def operation_count(spec: dict) -> int:
    return sum(len(operations) for operations in spec["paths"].values())


def test_swagger_ui_renders_every_operation_from_local_files(server, spec, page):
    page.requests.clear()
    page.blocked.clear()
    page.goto(server.url + "/docs")
    page.wait_for_selector(".opblock")
    assert page.locator(".opblock").count() == operation_count(spec)
    assert page.locator(".information-container .title").inner_text().startswith("helixlab")
    # an operation opens with its parameters' descriptions
    page.locator(".opblock-summary-path[data-path$='/meshes/{name}']").click()
    page.wait_for_selector("text=multiply the strip's thickness")
    assert page.problems == []
    assert f"{server.url}/static/vendor/swagger-ui-dist/swagger-ui-bundle.js" in page.requests
    assert f"{server.url}/openapi.json" in page.requests
    assert elsewhere(server, page) == []


def test_redoc_renders_every_operation_from_local_files(server, spec, page):
    page.requests.clear()
    page.blocked.clear()
    page.goto(server.url + "/redoc")
    page.wait_for_selector("[data-section-id*='/operation/']", state="attached")
    assert page.locator("[data-section-id*='/operation/']").count() == operation_count(spec)
    assert page.problems == []
    assert f"{server.url}/static/vendor/redoc/bundles/redoc.standalone.js" in page.requests
    assert elsewhere(server, page) == []


def test_without_the_vendor_files_the_docs_say_how_to_build_them(tmp_path, monkeypatch):
    monkeypatch.setattr(web, "VENDOR_MANIFEST", tmp_path / "manifest.json")
    for route in (web.swagger_ui, web.redoc):
        response = route(None)
        assert response.status_code == 503
        assert b"tools/web/build.py" in response.body


# -- the documentation in the repository ------------------------------------------------------


def _route_shape(path: str) -> str:
    """``/experiments/{experiment_id}/meshes/{name}`` → ``/experiments/{}/meshes/{}``."""
    return re.sub(r"\{[^}]*\}", "{}", path.removeprefix(API))


def test_the_rest_guide_names_every_route(spec):
    guide = (ROOT / "docs" / "rest.md").read_text()
    named = {
        _route_shape(p) for p in re.findall(r"`(?:GET|POST|DELETE|PUT|PATCH) (/[^`? ]+)", guide)
    }
    routes = {_route_shape(path) for path in spec["paths"]}
    assert routes <= named, sorted(routes - named)


def test_the_docs_link_to_files_that_exist():
    for page in (ROOT / "docs").glob("*.md"):
        for target in re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", page.read_text()):
            assert (page.parent / target).is_file(), (page.name, target)


def test_the_citation_names_the_software_and_the_paper():
    citation = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert citation["cff-version"] == "1.2.0" and citation["type"] == "software"
    assert citation["license"] == "MIT" and (ROOT / "LICENSE").read_text().startswith("MIT")
    (paper,) = citation["references"]
    assert [a["family-names"] for a in paper["authors"]] == ["Mutlu", "Alici", "Li"]
    assert "Helix-Forming" in paper["title"]
