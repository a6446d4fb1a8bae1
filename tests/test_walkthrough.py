"""The states a lab goes through (issue 11): runs at two voltages and three diameters with
repeats, re-fits at degrees 3–7 and back, a robust re-fit, a run that fails the quality gates
and a deletion. After every step ``/comparisons`` (JSON, CSV, figure), ``/models`` and
``/models/predict`` answer 200 and agree with each experiment's own ``/fit``. On SQLite and on
PostgreSQL + Redis with a separate worker; imported tracks keep it to a minute or two."""

from __future__ import annotations

import csv
import io
import math
import os
from collections import defaultdict

import numpy as np
import pytest

from pipeline.compare import rise_time
from services.media.files import format_tip_csv
from tests.service import serve
from tests.test_imported_tracks import metadata, post_track, track_of

DATABASE_URL = os.environ.get("DATABASE_URL")
REDIS_URL = os.environ.get("REDIS_URL")
DIAMETERS = (8.5, 10.5, 17.0)
VOLTAGES = (1.0, 1.5)
#: the groups with a second run
REPEATED = {(17.0, 1.5), (8.5, 1.0)}


def every_experiment(server) -> list[dict]:
    """All experiments, page by page as the Link header leads."""
    found, url = [], "/experiments?limit=3"
    while url:
        response = server.client.get(url)
        assert response.status_code == 200, response.text
        found += response.json()
        link = response.headers.get("link")
        url = link.split(">")[0].removeprefix("</api/v1") if link else None
    return found


def check(server) -> None:
    """Every science answer is 200 and uses exactly the run each experiment's /fit serves."""
    experiments = every_experiment(server)
    fits, served, failed = {}, {}, set()
    for e in experiments:
        response = server.client.get(f"/experiments/{e['experiment_id']}/fit")
        assert response.status_code == 200, response.text
        fits[e["experiment_id"]] = response.json()
        served[e["experiment_id"]] = (
            response.headers["Helixlab-Run"],
            response.headers["Helixlab-Digest"],
        )
        assert e["results_job_id"] == response.headers["Helixlab-Run"]
        if not e["quality"]["passed"]:
            failed.add(e["experiment_id"])
    by_id = {e["experiment_id"]: e for e in experiments}

    for d in DIAMETERS:
        models = server.client.get("/models", params={"outer_diameter_mm": d})
        assert models.status_code == 200, models.text
        body = models.json()
        mine = {i for i, e in by_id.items() if e["outer_diameter_mm"] == d}
        assert {m["experiment_id"] for m in body["models"]} == mine - failed
        assert {x["experiment_id"] for x in body["excluded"]} == mine & failed
        for m in body["models"]:
            assert (m["job_id"], m["fit_digest"]) == served[m["experiment_id"]]
            assert m["coefficients_u"] == fits[m["experiment_id"]]["coefficients_u"]
        prediction = server.client.get(
            "/models/predict", params={"outer_diameter_mm": d, "voltage_v": 1.25}
        )
        assert prediction.status_code == 200, prediction.text
        used = set(prediction.json()["job_ids"])
        assert used <= {served[i][0] for i in mine - failed} and used

    answer = server.client.get("/comparisons")
    assert answer.status_code == 200, answer.text
    answer = answer.json()
    groups = defaultdict(set)
    for i, e in by_id.items():
        if i not in failed:
            groups[(e["outer_diameter_mm"], e["voltage_v"])].add(i)
    assert [(g["outer_diameter_mm"], g["voltage_v"]) for g in answer["comparisons"]] == sorted(
        groups
    )
    for g in answer["comparisons"]:
        members = groups[(g["outer_diameter_mm"], g["voltage_v"])]
        assert g["n"] == len(members)
        assert {(r["job_id"], r["fit_digest"]) for r in g["runs"]} == {served[i] for i in members}
        finals = [
            rise_time(np.array([fits[i]["coefficients_u"][a] for a in "xyz"]), 1.0)[0]
            for i in members
        ]
        final = g["final_displacement_mm"]
        assert final["mean"] == pytest.approx(float(np.mean(finals)), rel=1e-9)
        assert (final["ci95"] is None) == (len(members) == 1)
        degrees = [fits[i]["degree"] for i in members]
        assert g["coefficients_u"]["runs"] == degrees.count(g["coefficients_u"]["degree"])
    assert {x["experiment_id"] for x in answer["excluded"]} == failed

    table = server.client.get("/comparisons", params={"format": "csv"})
    assert table.status_code == 200
    rows = list(csv.DictReader(io.StringIO(table.text)))
    counted = {(float(r["outer_diameter_mm"]), float(r["voltage_v"])): int(r["n"]) for r in rows}
    assert {k: n for k, n in counted.items() if n} == {k: len(v) for k, v in groups.items()}
    for fmt in ("png", "svg"):
        figure = server.client.get(f"/comparisons/figure.{fmt}")
        assert figure.status_code == 200, figure.text


def refit(server, experiment: str, params: dict) -> None:
    response = server.client.post(f"/experiments/{experiment}/runs", json={"params": params})
    assert response.status_code == 202, response.text
    assert server.wait(response.json()["job_id"])["status"] == "succeeded"


def walk(server) -> None:
    posted = {}
    for d in DIAMETERS:
        for v in VOLTAGES:
            for seed in range(2 if (d, v) in REPEATED else 1):
                t, tip = track_of(d, v, seed=seed)
                response = post_track(
                    server, format_tip_csv(t, tip), metadata(d, v, f"{d}-{v}-{seed}")
                )
                assert response.status_code == 202, response.text
                posted[(d, v, seed)] = response.json()
    for p in posted.values():
        assert server.wait(p["job_id"])["status"] == "succeeded"
    check(server)

    first = posted[(17.0, 1.5, 0)]["experiment_id"]
    for degree in (3, 4, 6, 7, 5):
        refit(server, first, {"fit": {"degree": degree}})
        assert server.client.get(f"/experiments/{first}/fit").json()["degree"] == degree
        check(server)

    refit(server, posted[(10.5, 1.0, 0)]["experiment_id"], {"fit": {"robust": True}})
    check(server)

    # most of the track lost: the run succeeds, fails the quality gate, and is left out
    t, tip = track_of(17.0, 1.0, seed=7)
    tip = tip.copy()
    tip[::2] = math.nan
    text = format_tip_csv(t, tip).decode().replace("nan", "")
    bad = post_track(server, text.encode(), metadata(17.0, 1.0, "mostly lost"))
    assert bad.status_code == 202, bad.text
    assert server.wait(bad.json()["job_id"])["status"] == "succeeded"
    shown = server.client.get(f"/experiments/{bad.json()['experiment_id']}").json()
    assert shown["quality"]["passed"] is False and "lost" in shown["quality"]["reasons"][0]
    check(server)

    gone = posted[(8.5, 1.0, 1)]["experiment_id"]
    assert server.client.delete(f"/experiments/{gone}").status_code == 204
    assert server.client.get(f"/experiments/{gone}/fit").status_code == 404
    check(server)


def test_the_walk_through_on_sqlite(tmp_path):
    with serve(tmp_path / "data") as server:
        walk(server)


@pytest.mark.skipif(
    not (DATABASE_URL and REDIS_URL), reason="DATABASE_URL and REDIS_URL name no services"
)
def test_the_walk_through_on_postgres_and_redis(tmp_path):
    from tests.test_soak import cluster

    with cluster(tmp_path, workers=1) as (server, _, _):
        walk(server)
