"""A lab's sequences of calls, found by hypothesis (issue 12): posts, re-runs with random
params (some failing the quality gates or a stage), reproductions, deletions and reads of
everything, against a real server. After every step: no answer was a 5xx, and ``/models``
(compact and full), ``/models/predict``, ``/comparisons`` and each experiment's ``/fit``,
``/runs`` and meshes use exactly its newest succeeded run; a deleted experiment is in none.

Imported tracks keep most runs to a second; one rendered video, posted once per module,
is re-run (its triangulate gates too) and posted again as a replicate (cache hits). On SQLite
and, when ``DATABASE_URL`` and ``REDIS_URL`` are set, on PostgreSQL + Redis with a separate
worker. Under CI the examples are derandomized, so a failure comes back the same and its
steps are printed; elsewhere ``HELIXLAB_STATEFUL_EXAMPLES`` and ``HELIXLAB_STATEFUL_STEPS`` run
more and longer ones.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    precondition,
    rule,
    run_state_machine_as_test,
)

from services.media.files import format_tip_csv
from tests.service import Server, metadata_of, synth
from tests.test_deletion import BACKENDS, backend
from tests.test_imported_tracks import metadata, post_track, track_of

DIAMETERS = (8.5, 10.5, 17.0)
VOLTAGES = (1.0, 1.5)
#: the rendered run's actuator and voltage
VIDEO = (17.0, 1.5)
#: an onset past the end of every run: the fit stage fails with its reason
FAILING_FIT = {"fit": {"onset_s": 1000.0}}
PREDICT_AT_V = 1.25

fit_params = st.fixed_dictionaries(
    {},
    optional={
        "degree": st.integers(3, 7),
        "robust": st.booleans(),
        "anchored": st.booleans(),
        "window_s": st.sampled_from([0.5, 2.0, 4.0]),
    },
)
reconstruct_params = st.fixed_dictionaries(
    {},
    optional={
        "model": st.sampled_from(["fixed-length", "fixed-radii"]),
        "links": st.integers(10, 120),
        "torsion_factor": st.floats(-10, 10),
    },
)
export_params = st.fixed_dictionaries(
    {},
    optional={
        "thickness_scale": st.floats(0.01, 100),
        "min_thickness_mm": st.floats(0, 2),
        "links": st.integers(20, 300),
    },
)
#: the video's own gates: a reprojection gate no run passes fails the quality gates, the run
#: succeeds and is left out of the science unless include_failed
triangulate_params = st.fixed_dictionaries(
    {},
    optional={
        "max_rms_px": st.sampled_from([0.001, 50.0]),
        "max_lost_fraction": st.sampled_from([0.0, 0.5]),
    },
)


def run_params(video: bool) -> st.SearchStrategy[dict]:
    stages = {"fit": fit_params, "reconstruct": reconstruct_params, "export": export_params}
    if video:
        stages["triangulate"] = triangulate_params
    valid = st.fixed_dictionaries({}, optional=stages)
    return st.one_of(valid, st.just(FAILING_FIT))


def mesh_options() -> st.SearchStrategy[dict]:
    return st.fixed_dictionaries(
        {},
        optional={
            "time_s": st.floats(0, 6),
            "links": st.integers(20, 300),
            "thickness_scale": st.floats(0.01, 100),
            "min_thickness_mm": st.floats(0, 2),
        },
    )


@dataclass
class Known:
    """What the test knows of one experiment: which runs it made and which is served."""

    diameter: float
    voltage: float
    video: bool
    #: the newest succeeded run (a job of kind run) and its fit degree: what results serve
    served: str
    degree: int
    #: the newest job of any kind and its status
    latest: str
    status: str = "succeeded"
    jobs: list[str] = field(default_factory=list)


def degree_of(params: dict) -> int:
    return params.get("fit", {}).get("degree", 5)


class Lab(RuleBasedStateMachine):
    """One lab's session; ``server``, the rendered run's folder and its experiment (which no
    rule deletes, so that its stages stay cached) are set by the test."""

    server: Server
    video_folder: Path
    video_experiment: str

    def __init__(self) -> None:
        super().__init__()
        self.known: dict[str, Known] = {}
        self.gone: set[str] = set()
        self.posts = 0

    @property
    def client(self) -> httpx.Client:
        return self.server.client

    def get(self, path: str, **params) -> httpx.Response:
        response = self.client.get(path, params=params)
        assert response.status_code < 500, (path, params, response.text)
        return response

    def order(self) -> list[str]:
        """The experiments in the order the steps made them: what a step draws from, so that
        a replay draws the same one (their ids are new every time)."""
        return list(self.known)

    # -- the start: the rendered run's experiment alone, at its upload's params ------------

    @initialize()
    def only_the_rendered_run(self) -> None:
        for e in self.get("/experiments", limit=500).json():
            if e["experiment_id"] != self.video_experiment:
                assert self.client.delete(f"/experiments/{e['experiment_id']}").status_code == 204
        # what earlier examples re-ran it with is no part of this one (cache hits: a second)
        again = self.client.post(f"/experiments/{self.video_experiment}/runs", json={})
        assert again.status_code == 202, again.text
        assert self.server.wait(again.json()["job_id"])["status"] == "succeeded"
        runs = self.get(f"/experiments/{self.video_experiment}/runs").json()
        self.known[self.video_experiment] = Known(
            *VIDEO,
            video=True,
            served=again.json()["job_id"],
            degree=5,
            latest=again.json()["job_id"],
            jobs=[r["job_id"] for r in runs],
        )

    # -- rules ------------------------------------------------------------------------------

    def _posted(self, response: httpx.Response, known: Known) -> None:
        assert response.status_code == 202, response.text
        posted = response.json()
        job = self.server.wait(posted["job_id"])
        assert job["status"] == "succeeded", job
        known.served = known.latest = posted["job_id"]
        known.jobs = [posted["job_id"]]
        self.known[posted["experiment_id"]] = known

    @rule(
        diameter=st.sampled_from(DIAMETERS),
        voltage=st.sampled_from(VOLTAGES),
        seed=st.integers(0, 3),
        lossy=st.booleans(),
    )
    def post_a_track(self, diameter: float, voltage: float, seed: int, lossy: bool) -> None:
        t, tip = track_of(diameter, voltage, seed=seed)
        if lossy:  # most of the track lost: the run succeeds and fails the quality gates
            tip = tip.copy()
            tip[::2] = math.nan
        csv = format_tip_csv(t, tip).replace(b"nan", b"")
        self.posts += 1
        label = f"{diameter}-{voltage}-{seed}-{self.posts}"
        response = post_track(self.server, csv, metadata(diameter, voltage, label))
        self._posted(response, Known(diameter, voltage, False, "", 5, ""))

    @rule(replicate=st.booleans())
    def post_the_video(self, replicate: bool) -> None:
        """The rendered run again: as a replicate, another experiment whose every stage is a
        cache hit; as it is, a duplicate (200) of the rendered run's experiment."""
        if not replicate:
            response = self.server.post_experiment(self.video_folder)
            assert response.status_code == 200, response.text
            assert response.json()["duplicate_of"] == self.video_experiment
            return
        document = metadata_of(self.video_folder)
        self.posts += 1
        document.update(label=f"replicate {self.posts}", replicate=True)
        response = self.server.post_experiment(self.video_folder, metadata=json.dumps(document))
        self._posted(response, Known(*VIDEO, True, "", 5, ""))

    @rule(data=st.data())
    def rerun(self, data: st.DataObject) -> None:
        experiment = data.draw(st.sampled_from(self.order()), label="experiment")
        known = self.known[experiment]
        params = data.draw(run_params(known.video), label="params")
        response = self.client.post(f"/experiments/{experiment}/runs", json={"params": params})
        assert response.status_code == 202, response.text
        job = self.server.wait(response.json()["job_id"])
        known.latest, known.status = job["job_id"], job["status"]
        known.jobs.append(job["job_id"])
        if params == FAILING_FIT:
            assert job["status"] == "failed", job
        if job["status"] == "failed":
            # a failed stage with its reason, not a fault retried until it gave up
            assert "stage " in job["error"] and "attempts" not in job["error"], job
            return
        known.served, known.degree = job["job_id"], degree_of(params)

    @rule(data=st.data())
    def reproduce(self, data: st.DataObject) -> None:
        experiment = data.draw(st.sampled_from(self.order()), label="experiment")
        response = self.client.post(f"/experiments/{experiment}/reproduce", params={"wait_s": 120})
        assert response.status_code == 200, response.text
        report = response.json()
        assert report.get("all_match"), report
        known = self.known[experiment]
        known.latest, known.status = report["job_id"], "succeeded"
        known.jobs.append(report["job_id"])

    @precondition(lambda self: len(self.known) > 1)
    @rule(data=st.data())
    def delete(self, data: st.DataObject) -> None:
        deletable = [i for i in self.order() if i != self.video_experiment]
        experiment = data.draw(st.sampled_from(deletable), label="experiment")
        assert self.client.delete(f"/experiments/{experiment}").status_code == 204
        self.gone.add(experiment)
        del self.known[experiment]

    @rule(data=st.data())
    def read_a_mesh(self, data: st.DataObject) -> None:
        experiment = data.draw(st.sampled_from(self.order()), label="experiment")
        options = data.draw(mesh_options(), label="options")
        name = data.draw(st.sampled_from(["final.stl", "final.glb", "rest.stl"]), label="mesh")
        url = f"/experiments/{experiment}/meshes/{name}"
        response = self.get(url, **options)
        assert response.status_code == 200, response.text
        assert response.headers["Helixlab-Run"] == self.known[experiment].served
        assert response.headers["Helixlab-Digest"] == hashlib.sha256(response.content).hexdigest()
        # a no-op option serves the run's own mesh (its export params, not the defaults)
        served = self.get(url)
        noop = self.get(url, min_thickness_mm=0)
        assert noop.content == served.content, (url, served.headers, noop.headers)

    @precondition(lambda self: len(self.known) > 1)
    @rule(fmt=st.sampled_from(["png", "svg"]), include_failed=st.booleans())
    def read_the_figure_and_the_table(self, fmt: str, include_failed: bool) -> None:
        for path, params in (
            (f"/comparisons/figure.{fmt}", {"include_failed": include_failed}),
            ("/comparisons", {"format": "csv", "include_failed": include_failed}),
        ):
            response = self.get(path, **params)
            # 404 only when every run failed the quality gates and those are left out
            assert response.status_code in ((200,) if include_failed else (200, 404)), (
                path,
                response.text,
            )

    @rule(data=st.data())
    def read_the_results(self, data: st.DataObject) -> None:
        """Each result of the served run says it is that run's; the figure is drawn once."""
        experiment = data.draw(st.sampled_from(self.order()), label="experiment")
        figure = data.draw(st.sampled_from(["trajectory.png", "shape.svg"]), label="figure")
        base = f"/experiments/{experiment}"
        for path in ("track", "reconstruction", f"figures/{figure}", "meshes/rest.stl"):
            response = self.get(f"{base}/{path}")
            assert response.status_code == 200, (path, response.text)
            assert response.headers["Helixlab-Run"] == self.known[experiment].served, path
        provenance = self.get(f"{base}/provenance", run=self.known[experiment].served).json()
        assert {r["job_id"] for r in provenance} == {self.known[experiment].served}

    @rule(data=st.data())
    def compare_a_diameter(self, data: st.DataObject) -> None:
        d = data.draw(st.sampled_from(DIAMETERS), label="diameter")
        mine = {k.voltage for k in self.known.values() if k.diameter == d}
        answer = self.get("/comparisons", outer_diameter_mm=d, include_failed=True)
        if not mine:
            assert answer.status_code == 404, answer.text
            return
        assert answer.status_code == 200, answer.text
        groups = answer.json()["comparisons"]
        assert {(g["outer_diameter_mm"], g["voltage_v"]) for g in groups} == {(d, v) for v in mine}

    # -- invariants -------------------------------------------------------------------------

    @invariant()
    def experiments_say_their_runs(self) -> None:
        listed = {e["experiment_id"]: e for e in self.get("/experiments", limit=500).json()}
        assert set(listed) == set(self.known)
        for experiment, known in self.known.items():
            shown = self.get(f"/experiments/{experiment}").json()
            assert shown == listed[experiment]
            assert (shown["results_job_id"], shown["latest_job_id"], shown["status"]) == (
                known.served,
                known.latest,
                known.status,
            ), shown
            runs = self.get(f"/experiments/{experiment}/runs").json()
            assert [r["job_id"] for r in runs] == known.jobs
            (current,) = [r for r in runs if r["current"]]
            assert current["job_id"] == known.served
            assert shown["quality"] == current["quality"]
        for experiment in self.gone:
            for path in ("", "/fit", "/runs", "/meshes/final.stl"):
                assert self.get(f"/experiments/{experiment}{path}").status_code == 404

    @invariant()
    def the_science_uses_each_experiments_served_run(self) -> None:
        fits, served, passed = {}, {}, {}
        for experiment, known in self.known.items():
            response = self.get(f"/experiments/{experiment}/fit")
            assert response.status_code == 200, response.text
            assert response.headers["Helixlab-Run"] == known.served
            assert response.json()["degree"] == known.degree
            fits[experiment] = response.json()
            served[experiment] = (known.served, response.headers["Helixlab-Digest"])
            runs = self.get(f"/experiments/{experiment}/runs").json()
            (current,) = [r for r in runs if r["current"]]
            passed[experiment] = current["quality"]["passed"]
        for d in DIAMETERS:
            mine = {i for i, k in self.known.items() if k.diameter == d}
            self._models(d, mine, fits, served, passed)
            self._prediction(d, mine, served, passed)
        self._comparisons(served, passed)

    def _models(self, d, mine, fits, served, passed) -> None:
        for detail in ("compact", "full"):
            for include_failed in (False, True):
                answer = self.get(
                    "/models",
                    outer_diameter_mm=d,
                    detail=detail,
                    include_failed=include_failed,
                    limit=500,
                )
                assert answer.status_code == 200, answer.text
                body = answer.json()
                listed = {m["experiment_id"]: m for m in body["models"]}
                left_out = {x["experiment_id"]: x["job_id"] for x in body["excluded"]}
                expected = mine if include_failed else {i for i in mine if passed[i]}
                assert set(listed) == expected, (detail, include_failed)
                assert left_out == {i: served[i][0] for i in mine - expected}
                for i, m in listed.items():
                    assert (m["job_id"], m["fit_digest"]) == served[i]
                    assert m["degree"] == fits[i]["degree"]
                    if detail == "full":
                        assert m["fit"] == fits[i]
                    else:
                        assert m["coefficients_u"] == fits[i]["coefficients_u"]

    def _prediction(self, d, mine, served, passed) -> None:
        for include_failed in (False, True):
            answer = self.get(
                "/models/predict",
                outer_diameter_mm=d,
                voltage_v=PREDICT_AT_V,
                include_failed=include_failed,
            )
            usable = mine if include_failed else {i for i in mine if passed[i]}
            if not usable:
                assert answer.status_code == 404, answer.text
                continue
            assert answer.status_code == 200, answer.text
            body = answer.json()
            assert set(body["job_ids"]) <= {served[i][0] for i in usable}
            used = set(body["job_ids"]) | {x["job_id"] for x in body["excluded"]}
            assert used == {served[i][0] for i in mine}

    def _comparisons(self, served, passed) -> None:
        for include_failed in (False, True):
            answer = self.get("/comparisons", include_failed=include_failed)
            assert answer.status_code == 200, answer.text
            body = answer.json()
            members = {
                (r["experiment_id"], r["job_id"], r["fit_digest"])
                for g in body["comparisons"]
                for r in g["runs"]
            }
            expected = {i for i in served if include_failed or passed[i]}
            assert members == {(i, *served[i]) for i in expected}
            assert {(x["experiment_id"], x["job_id"]) for x in body["excluded"]} == {
                (i, served[i][0]) for i in set(served) - expected
            }
            for g in body["comparisons"]:
                known = [self.known[r["experiment_id"]] for r in g["runs"]]
                assert {(k.diameter, k.voltage) for k in known} == {
                    (g["outer_diameter_mm"], g["voltage_v"])
                }
                assert g["n"] == len(g["runs"])

    @invariant()
    def no_answer_was_a_server_error(self) -> None:
        assert self.server.errors == [], self.server.errors


#: examples x steps: about a minute a backend on 2 cores (the README's test command)
EXAMPLES = int(os.environ.get("HELIXLAB_STATEFUL_EXAMPLES", "4"))
STEPS = int(os.environ.get("HELIXLAB_STATEFUL_STEPS", "10"))
#: the checks after every step read every experiment several times: longer runs than CI's
#: pass the token's default rate limit (tests/test_limits.py tests it)
UNLIMITED = {"HELIXLAB_RATE_LIMIT_PER_S": "100000", "HELIXLAB_RATE_LIMIT_BURST": "1000000"}


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    return synth(tmp_path_factory.mktemp("video") / "run", *VIDEO, "--duration-s", "2")


def watch_errors(server: Server) -> None:
    """Every 5xx any request of the test got, in ``server.errors``."""
    server.errors = []

    def check(response: httpx.Response) -> None:
        if response.status_code >= 500:
            response.read()
            server.errors.append(
                f"{response.request.method} {response.request.url}: {response.text}"
            )

    server.client.event_hooks["response"].append(check)


@pytest.mark.parametrize("name", BACKENDS)
def test_a_labs_sequences_keep_every_answer_in_agreement(name, rendered, tmp_path):
    with backend(name, tmp_path, **UNLIMITED) as (server, _):
        watch_errors(server)
        posted = server.post_experiment(rendered)
        assert posted.status_code == 202, posted.text
        assert server.wait(posted.json()["job_id"])["status"] == "succeeded"
        Lab.server, Lab.video_folder = server, rendered
        Lab.video_experiment = posted.json()["experiment_id"]
        run_state_machine_as_test(
            Lab,
            settings=settings(
                max_examples=EXAMPLES,
                stateful_step_count=STEPS,
                deadline=None,
                derandomize=bool(os.environ.get("CI")),
                print_blob=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
                database=None if os.environ.get("CI") else settings.default.database,
            ),
        )
