"""A typed client of the helixlab REST API (``docs/rest.md``), for notebooks and scripts.

>>> from helixlab.client import Client
>>> client = Client("http://127.0.0.1:8000", "hlx_...")  # doctest: +SKIP
>>> job = client.submit("side.mp4", "iso.mp4", "metadata.json")  # doctest: +SKIP
>>> client.wait(job.job_id)["status"]  # doctest: +SKIP
'succeeded'
>>> client.get_all(job.experiment_id, "results/")  # doctest: +SKIP

Every refusal of the service is a ``HelixlabError`` with its HTTP status and the server's
``detail``. The ``helixlab submit`` and ``helixlab get`` commands are this module's methods.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

from helixlab.names import MESH_NAMES, run_prefix

API = "/api/v1"
FINISHED = ("succeeded", "failed")
FIGURE_NAMES = ("trajectory", "shape", "sequence")
#: every result of an experiment: the file name ``download`` takes → its path under the experiment
RESULTS: dict[str, str] = {
    "experiment.json": "",
    "track.json": "track",
    "track.csv": "track?format=csv",
    "fit.json": "fit",
    "reconstruction.json": "reconstruction",
    **{name: f"meshes/{name}" for name in MESH_NAMES},
    "record.mcap": "record.mcap",
    **{f"{name}.{fmt}": f"figures/{name}.{fmt}" for name in FIGURE_NAMES for fmt in ("png", "svg")},
    "provenance.json": "provenance",
}
#: ``progress(job)`` is called with every polled job document
Progress = Callable[[dict[str, Any]], None]
PathLike = str | os.PathLike[str]


class HelixlabError(Exception):
    """The service refused a request (``status`` its HTTP status, ``detail`` its reason), or
    could not be reached (``status`` None)."""

    def __init__(self, status: int | None, detail: str, url: str = "") -> None:
        self.status, self.detail, self.url = status, detail, url
        where = f" ({url})" if url else ""
        prefix = f"HTTP {status}: " if status is not None else ""
        super().__init__(f"{prefix}{detail}{where}")


@dataclass(frozen=True)
class Submitted:
    """What ``Client.submit`` answers: the new (or, with the same idempotency key, the same)
    experiment and the job that runs it."""

    experiment_id: str
    job_id: str


class Client:
    """One helixlab service at ``url`` (``http://host:port``), with a token.

    Parameters
    ----------
    url : str
        The service's base URL, without ``/api/v1``.
    token : str
        A read token (``write`` to submit), from ``helixlab token create``.
    timeout_s : float
        Per request, seconds.
    """

    def __init__(self, url: str, token: str, timeout_s: float = 120.0) -> None:
        self.url = url.rstrip("/")
        self._http = httpx.Client(
            base_url=self.url + API,
            headers={"Authorization": f"Bearer {token}"},
            timeout=timeout_s,
        )

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    # -- requests ------------------------------------------------------------------------

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        try:
            response = self._http.request(method, path, **kwargs)
        except httpx.HTTPError as e:
            raise HelixlabError(None, f"cannot reach {self.url}: {e}") from None
        _check(response)
        return response

    def _json(self, path: str, **kwargs: Any) -> Any:
        return self._request("GET", path, **kwargs).json()

    # -- the operations ------------------------------------------------------------------

    def submit(
        self,
        side: PathLike | None = None,
        iso: PathLike | None = None,
        metadata: PathLike | Mapping[str, Any] = "metadata.json",
        *,
        recording: PathLike | None = None,
        idempotency_key: str | None = None,
    ) -> Submitted:
        """Upload a run: the ``side`` and ``iso`` videos, or one MCAP ``recording``, with its
        ``metadata`` (a JSON file or the document itself); the job is queued."""
        if isinstance(metadata, Mapping):
            text = json.dumps(metadata)
        else:
            text = Path(metadata).read_text(encoding="utf-8")
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        with ExitStack() as stack:
            files: dict[str, Any] = {"metadata": (None, text, "application/json")}
            for part, path in (("side", side), ("iso", iso), ("recording", recording)):
                if path is not None:
                    handle = stack.enter_context(open(path, "rb"))
                    files[part] = (Path(path).name, handle, "application/octet-stream")
            answer = self._request("POST", "/experiments", files=files, headers=headers).json()
        return Submitted(answer["experiment_id"], answer["job_id"])

    def job(self, job_id: str) -> dict[str, Any]:
        """A job: ``status`` and per stage its name, status and progress (0–1)."""
        return self._json(f"/jobs/{job_id}")

    def wait(
        self,
        job_id: str,
        progress: Progress | None = None,
        poll_s: float = 0.5,
        timeout_s: float | None = None,
    ) -> dict[str, Any]:
        """Poll a job until it succeeded or failed (``timeout_s``: ``TimeoutError`` after it);
        ``progress`` sees every job document polled. Returns the last one."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if progress is not None:
                progress(job)
            if job["status"] in FINISHED:
                return job
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job['status']} after {timeout_s:g} s")
            time.sleep(poll_s)

    def experiment(self, experiment_id: str) -> dict[str, Any]:
        """An experiment: label, diameter, voltage, metadata, status, links."""
        return self._json(f"/experiments/{experiment_id}")

    def track(self, experiment_id: str) -> dict[str, Any]:
        """The 3D tip track: ``frames`` and ``quality`` (``passed``, ``reasons``)."""
        return self._json(f"/experiments/{experiment_id}/track")

    def fit(self, experiment_id: str) -> dict[str, Any]:
        """The quintic parameter set."""
        return self._json(f"/experiments/{experiment_id}/fit")

    def reconstruction(self, experiment_id: str) -> dict[str, Any]:
        """Per-frame helix parameters."""
        return self._json(f"/experiments/{experiment_id}/reconstruction")

    def quality_passed(self, experiment_id: str) -> bool:
        """Whether the run's track passed the quality gates (True when it has no track)."""
        try:
            return bool(self.track(experiment_id)["quality"]["passed"])
        except HelixlabError as e:
            if e.status == 404:
                return True
            raise

    def download(self, experiment_id: str, name: str, path: PathLike, **params: Any) -> Path:
        """Save one result (a name of ``RESULTS``: ``final.stl``, ``record.mcap``,
        ``trajectory.png``, ``track.csv`` …) to ``path``; ``params`` are the route's query
        (``thickness_scale=4``). Written whole or not at all."""
        if name not in RESULTS:
            raise ValueError(f"no result {name!r}; there are {', '.join(RESULTS)}")
        route = f"/experiments/{experiment_id}"
        if RESULTS[name]:
            route += "/" + RESULTS[name]
        path = Path(path)
        partial = path.with_name(f".{path.name}.part")
        try:
            with self._http.stream("GET", route, params=params or None) as response:
                if response.is_error:
                    response.read()
                    _check(response)
                with open(partial, "wb") as f:
                    for chunk in response.iter_bytes():
                        f.write(chunk)
            os.replace(partial, path)
        except httpx.HTTPError as e:
            raise HelixlabError(None, f"cannot reach {self.url}: {e}") from None
        finally:
            partial.unlink(missing_ok=True)
        return path

    def get_all(self, experiment_id: str, out: PathLike) -> dict[str, Path]:
        """Save every result of an experiment into the folder ``out``, each named after the
        run (``17mm-1.5V-run-3-final.stl``). Results the run has not got (a run that failed
        early, say) are left out. Returns result name → path written."""
        experiment = self.experiment(experiment_id)
        prefix = run_prefix(experiment)
        folder = Path(out)
        folder.mkdir(parents=True, exist_ok=True)
        written: dict[str, Path] = {}
        for name in RESULTS:
            try:
                written[name] = self.download(experiment_id, name, folder / f"{prefix}-{name}")
            except HelixlabError as e:
                if e.status != 404:
                    raise
        return written


def _check(response: httpx.Response) -> None:
    if response.is_success:
        return
    try:
        detail = response.json().get("detail", response.text)
    except (ValueError, AttributeError):
        detail = response.text or response.reason_phrase
    if not isinstance(detail, str):
        detail = json.dumps(detail)
    raise HelixlabError(response.status_code, detail, str(response.request.url))
