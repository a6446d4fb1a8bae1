"""``helixlab.client`` and ``helixlab submit`` / ``get`` against a real ``helixlab serve``."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import pytest
import trimesh

from helixlab.client import RESULTS, Client, HelixlabError, run_prefix
from tests.service import helixlab, serve, synth

# 640×480: at smaller sizes the tip is lost in more frames than the quality gate allows
SHORT = ("--duration-s", "2", "--noise", "2")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("client")
    folder = synth(root / "run", 17.0, 1.5, *SHORT)
    metadata = json.loads((folder / "metadata.json").read_text())
    metadata["label"] = "17mm run 3/ok?"
    (folder / "metadata.json").write_text(json.dumps(metadata))
    # the iso camera 10 mm off where it was: the track fails the reprojection gate (tens of
    # pixels, more than the run can refine away)
    metadata["cameras"]["iso"]["t"][0] += 10.0
    (root / "moved-camera.json").write_text(json.dumps(metadata))
    # a marker colour nothing in the videos has: no tip anywhere, the fit cannot be made
    metadata = json.loads((folder / "metadata.json").read_text())
    metadata["tracking"]["marker"] = {"hsv_low": [100, 250, 250], "hsv_high": [101, 255, 255]}
    (root / "no-marker.json").write_text(json.dumps(metadata))
    return root, folder


@pytest.fixture(scope="module")
def server(run):
    root, _ = run
    with serve(root / "data") as server:
        yield server


def submit(server, folder, metadata, *extra, env_token=True):
    env = dict(server.env, HELIXLAB_URL=server.url)
    if env_token:
        env["HELIXLAB_TOKEN"] = server.token
    args = ["submit", "--side", folder / "side.mp4", "--iso", folder / "iso.mp4"]
    return helixlab(*args, "--metadata", metadata, *extra, env=env)


def test_submit_waits_and_get_saves_every_result_named_after_the_run(server, run, tmp_path):
    _, folder = run
    submitted = submit(server, folder, folder / "metadata.json", "--wait")
    assert submitted.returncode == 0, submitted.stderr
    answer = json.loads(submitted.stdout)
    assert answer["status"] == "succeeded" and answer["quality_passed"]
    # not a terminal: a plain line per stage change, no bar
    assert "export: succeeded" in submitted.stderr.splitlines()
    assert "\r" not in submitted.stderr

    got = helixlab(
        "get",
        answer["experiment_id"],
        "--out",
        tmp_path / "results",
        "--url",
        server.url,
        "--token",
        server.token,
    )
    assert got.returncode == 0, got.stderr
    # every result, the label made safe for file systems; the paths printed in that order
    want = [tmp_path / "results" / f"17mm-1.5V-17mm-run-3-ok-{name}" for name in RESULTS]
    assert sorted((tmp_path / "results").iterdir()) == sorted(want)
    assert got.stdout.split() == [str(path) for path in want]
    mesh = trimesh.load(tmp_path / "results" / "17mm-1.5V-17mm-run-3-ok-final.stl")
    assert mesh.is_watertight
    stl = server.client.get(f"/experiments/{answer['experiment_id']}/meshes/final.stl")
    assert (tmp_path / "results" / "17mm-1.5V-17mm-run-3-ok-final.stl").read_bytes() == stl.content
    track = json.loads((tmp_path / "results" / "17mm-1.5V-17mm-run-3-ok-track.json").read_text())
    assert track["quality"]["passed"]


def test_the_python_client_has_the_same_operations(server, run, tmp_path):
    _, folder = run
    with Client(server.url, server.token) as client:
        submitted = client.submit(
            folder / "side.mp4",
            folder / "iso.mp4",
            folder / "metadata.json",
            idempotency_key="python client",
        )
        seen = []
        job = client.wait(submitted.job_id, progress=seen.append, poll_s=0.2)
        assert job["status"] == "succeeded"
        assert seen[-1] == job and len(seen) >= 1
        # the same key posts the run once
        again = client.submit(
            folder / "side.mp4",
            folder / "iso.mp4",
            folder / "metadata.json",
            idempotency_key="python client",
        )
        assert again == submitted

        experiment = client.experiment(submitted.experiment_id)
        assert run_prefix(experiment) == "17mm-1.5V-17mm-run-3-ok"
        track, fit = client.track(submitted.experiment_id), client.fit(submitted.experiment_id)
        assert track["quality"]["passed"] and fit["degree"] == 5
        frames = client.reconstruction(submitted.experiment_id)["frames"]
        assert len(frames) == len(track["frames"])

        thick = client.download(
            submitted.experiment_id, "final.stl", tmp_path / "thick.stl", thickness_scale=4
        )
        thin = client.download(submitted.experiment_id, "final.stl", tmp_path / "thin.stl")
        assert trimesh.load(thick).volume == pytest.approx(4 * trimesh.load(thin).volume, 0.05)

        with pytest.raises(HelixlabError) as missing:
            client.fit("no-such-experiment")
        assert missing.value.status == 404 and "no-such-experiment" in missing.value.detail
        with pytest.raises(ValueError, match="no result"):
            client.download(submitted.experiment_id, "final.obj", tmp_path / "x")
        assert not list(tmp_path.glob(".*part"))

    with Client(server.url, "hlx_wrong") as client, pytest.raises(HelixlabError) as refused:
        client.experiment(submitted.experiment_id)
    assert refused.value.status == 401 and refused.value.detail


def test_a_failed_job_exits_1_with_its_error(server, run):
    root, folder = run
    result = submit(server, folder, root / "no-marker.json", "--wait")
    assert result.returncode == 1, result.stderr
    assert json.loads(result.stdout)["status"] == "failed"
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("helixlab submit: job failed: ") and len(last) > 30


def test_a_run_failing_the_quality_gates_exits_3(server, run):
    root, folder = run
    result = submit(server, folder, root / "moved-camera.json", "--wait")
    assert result.returncode == 3, result.stderr
    answer = json.loads(result.stdout)
    assert answer["status"] == "succeeded" and answer["quality_passed"] is False
    assert "reprojection" in result.stderr.splitlines()[-1]


def test_without_wait_it_prints_the_ids_at_once(server, run):
    # the key of the run above: no second job
    _, folder = run
    result = submit(server, folder, folder / "metadata.json", "--idempotency-key", "python client")
    assert result.returncode == 0, result.stderr
    assert set(json.loads(result.stdout)) == {"experiment_id", "job_id"}


@pytest.mark.parametrize(
    "case, message",
    [
        ("bad token", "HTTP 401"),
        ("no token", "no token: --token T or HELIXLAB_TOKEN"),
        ("no side", "give --side and --iso"),
        ("no experiment", "HTTP 404"),
    ],
)
def test_refusals_are_one_line_and_exit_2(server, run, tmp_path, case, message):
    _, folder = run
    if case == "bad token":
        result = submit(server, folder, folder / "metadata.json", "--token", "hlx_wrong")
    elif case == "no token":
        result = submit(server, folder, folder / "metadata.json", env_token=False)
    elif case == "no side":
        env = dict(server.env, HELIXLAB_URL=server.url, HELIXLAB_TOKEN=server.token)
        args = ("submit", "--iso", folder / "iso.mp4", "--metadata", folder / "metadata.json")
        result = helixlab(*args, env=env)
    else:
        args = ("get", "nope", "--out", tmp_path / "x", "--url", server.url)
        result = helixlab(*args, "--token", server.token, env=server.env)
    assert result.returncode == 2, result.stderr
    assert len(result.stderr.splitlines()) == 1 and message in result.stderr
    assert "Traceback" not in result.stderr


def test_uploads_refused_at_once_name_the_part_and_the_cause(server, run, tmp_path):
    _, folder = run
    metadata = json.loads((folder / "metadata.json").read_text())
    for camera in metadata["cameras"].values():  # an anipose calibration in metres
        camera["t"] = [v / 1000 for v in camera["t"]]
    (tmp_path / "metres.json").write_text(json.dumps(metadata))
    with Client(server.url, server.token) as client:
        with pytest.raises(HelixlabError) as metres:
            client.submit(folder / "side.mp4", folder / "iso.mp4", tmp_path / "metres.json")
        assert metres.value.status == 422
        assert "cameras.side" in metres.value.detail and "millimetres" in metres.value.detail

        capture, images = cv2.VideoCapture(str(folder / "side.mp4")), []
        while (frame := capture.read())[0]:
            images.append(frame[1])
        capture.release()
        size = images[0].shape[1::-1]
        writer = cv2.VideoWriter(
            str(tmp_path / "side.mjpeg"), cv2.VideoWriter_fourcc(*"MJPG"), 30, size
        )
        for image in images:
            writer.write(image)
        writer.release()
        with pytest.raises(HelixlabError) as raw:
            client.submit(tmp_path / "side.mjpeg", folder / "iso.mp4", folder / "metadata.json")
        assert raw.value.status == 422
        assert raw.value.detail.startswith("side: a raw MJPEG stream states no frame rate")


def test_the_client_imports_without_numpy_or_opencv():
    code = "import sys, helixlab.client; print(sorted({'numpy', 'cv2'} & set(sys.modules)))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"
