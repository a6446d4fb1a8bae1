"""The web page served at ``/``: its static routes, its build step, and the page itself driven
in Debian's headless Chromium against a real ``helixlab serve`` (token, upload, progress,
experiment page with the 3D view, figures and downloads, comparisons)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from api.routes import web
from pipeline.stages import RECORD_NAME, media_type
from tests.service import API, serve, synth

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = Path("/usr/bin/chromium")
# headless Chromium without a GPU, offline: WebGL through SwiftShader (ANGLE's CPU backend)
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]
DOWNLOADS = {
    "final.stl": ("model/stl", None),
    "rest.stl": ("model/stl", None),
    "final.glb": ("model/gltf-binary", b"glTF"),
    "animated.glb": ("model/gltf-binary", b"glTF"),
    RECORD_NAME: (media_type(RECORD_NAME), b"\x89MCAP0\r\n"),
    "track.csv": ("text/csv", b"t_s,"),
}


def required(what: str, present: bool) -> None:
    """Skip without ``what`` on a developer's machine; under CI its absence is a failure."""
    if not present:
        if os.environ.get("CI"):
            pytest.fail(f"{what} is missing, and CI must run this test")
        pytest.skip(f"{what} is missing")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("web")
    with serve(root / "data") as running:
        yield running


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    return synth(tmp_path_factory.mktemp("run"), 17.0, 1.5, "--duration-s", "4", "--noise", "2")


# -- the routes, over plain HTTP ---------------------------------------------------------------


def test_the_page_and_its_files_are_served_without_a_token(server):
    required("the built vendor folder (tools/web/build.py)", web.vendor_missing() is None)
    page = httpx.get(server.url + "/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert 'type="importmap"' in page.text
    for path in re.findall(r'"(/static/[^"]+[^/])"', page.text):  # files, not the addons prefix
        found = httpx.get(server.url + path)
        assert found.status_code == 200, path
    module = httpx.get(server.url + "/static/js/main.js")
    assert module.headers["content-type"].startswith("text/javascript")
    assert module.headers["cache-control"] == "no-cache"


@pytest.mark.parametrize(
    "path",
    [
        "/static/nothing.js",
        "/static/js",  # a folder is no file
        "/static/%2e%2e/web.py",
        "/static/..%2F..%2Fpyproject.toml",
        "/static/%2Fetc%2Fpasswd",
        "/static/js%00.js",
    ],
)
def test_no_static_path_leaves_the_static_folder(server, path):
    response = httpx.get(server.url + path)
    assert response.status_code == 404, response.text
    assert response.headers["content-type"] == "application/json"
    assert "no static file" in response.json()["detail"]


def test_the_page_is_no_api_operation(server):
    paths = httpx.get(server.url + "/openapi.json").json()["paths"]
    assert paths, "the API's operations are documented"
    assert all(path.startswith(API) for path in paths), sorted(paths)


def test_without_its_vendor_files_the_page_says_how_to_build_them(tmp_path, monkeypatch):
    monkeypatch.setattr(web, "VENDOR_MANIFEST", tmp_path / "manifest.json")
    response = web.index()
    assert response.status_code == 503
    assert b"npm ci --prefix tools/web" in response.body
    assert b"tools/web/build.py" in response.body
    (tmp_path / "manifest.json").write_text(json.dumps({"files": ["three/build/three.js"]}))
    assert web.vendor_missing() == "missing three/build/three.js"
    assert b"missing three/build/three.js" in web.index().body
    (tmp_path / "three" / "build").mkdir(parents=True)
    (tmp_path / "three" / "build" / "three.js").write_text("")
    assert web.vendor_missing() is None


def test_the_build_copies_the_pinned_three_and_every_module_it_imports(tmp_path):
    package = ROOT / "tools" / "web" / "node_modules" / "three"
    required("three in tools/web/node_modules (npm ci --prefix tools/web)", package.is_dir())
    pinned = json.loads((ROOT / "tools" / "web" / "package.json").read_text())
    lock = json.loads((ROOT / "tools" / "web" / "package-lock.json").read_text())
    version = pinned["dependencies"]["three"]
    assert re.fullmatch(r"\d+\.\d+\.\d+", version)
    assert lock["packages"]["node_modules/three"]["version"] == version

    out = tmp_path / "vendor"
    built = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "web" / "build.py"), "--out", str(out)],
        capture_output=True,
        text=True,
    )
    assert built.returncode == 0, built.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["three"] == version
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()) == sorted(
        [*manifest["files"], "manifest.json"]
    )
    # every relative import of every copied module resolves to a copied file
    for name in manifest["files"]:
        if name.endswith(".js"):
            source = (out / name).read_text()
            for target in re.findall(r"""\b(?:from|import)\s*['"](\.{1,2}/[^'"]+)['"]""", source):
                assert ((out / name).parent / target).resolve().is_file(), (name, target)
    # the page's import map names files the build made
    index = (ROOT / "api" / "static" / "index.html").read_text()
    importmap = json.loads(re.search(r'type="importmap">(.*?)</script>', index, re.S).group(1))
    assert (out / importmap["imports"]["three"].removeprefix("/static/vendor/")).is_file()
    assert (out / importmap["imports"]["three/addons/"].removeprefix("/static/vendor/")).is_dir()


def test_the_build_refuses_a_missing_install_in_one_line(tmp_path):
    script = tmp_path / "build.py"
    script.write_text((ROOT / "tools" / "web" / "build.py").read_text())
    pins = {"three": "1.2.3", "swagger-ui-dist": "1.2.3", "redoc": "1.2.3"}
    (tmp_path / "package.json").write_text(json.dumps({"dependencies": pins}))
    result = subprocess.run(
        [sys.executable, str(script), "--out", str(tmp_path / "vendor")],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "npm ci --prefix tools/web" in result.stderr
    assert not (tmp_path / "vendor").exists()


# -- the page, in a browser ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def browser():
    required(str(CHROMIUM), CHROMIUM.exists())
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(
            executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True
        )
        try:
            yield chromium
        finally:
            chromium.close()


def differing_pixels(png: bytes, colour_hex: str, tolerance: int = 6) -> np.ndarray:
    """Mask of the pixels of a PNG screenshot that are not ``colour_hex`` (``#rrggbb``)."""
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(int)
    rgb = [int(colour_hex[i : i + 2], 16) for i in (1, 3, 5)]
    return np.abs(image - rgb[::-1]).max(axis=-1) > tolerance


def frame_drawn(page) -> None:
    page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")


def test_the_page_from_token_to_results(server, run, browser):
    required("the built vendor folder (tools/web/build.py)", web.vendor_missing() is None)
    metadata = json.loads((run / "metadata.json").read_text())
    actuator = metadata["actuator"]
    operations = httpx.get(server.url + "/openapi.json").json()["paths"]

    context = browser.new_context(viewport={"width": 1280, "height": 900}, accept_downloads=True)
    page = context.new_page()
    page.set_default_timeout(30_000)
    requests, problems = [], []  # every request: (url, its Authorization header)
    page.on("request", lambda r: requests.append((r.url, r.headers.get("authorization"))))
    page.on("pageerror", lambda e: problems.append(str(e)))
    page.goto(server.url + "/")

    # a wrong token is refused with the API's detail; the right one opens the page
    page.fill("#token-form input[name=token]", "not-a-token")
    page.click("#token-form button[type=submit]")
    page.wait_for_selector("#token-form .error:has-text('unknown token')")
    page.fill("#token-form input[name=token]", server.token)
    page.click("#token-form button[type=submit]")
    page.wait_for_selector("#upload-form")

    form = "#upload-form"
    page.set_input_files(f"{form} input[name=side]", run / "side.mp4")
    page.set_input_files(f"{form} input[name=iso]", run / "iso.mp4")
    page.set_input_files(f"{form} input[name=cameras_file]", run / "metadata.json")
    page.fill(f"{form} input[name=label]", "web run")
    for name in ("outer_diameter_mm", "inner_radius_mm", "coils", "width_mm", "thickness_mm"):
        page.fill(f"{form} input[name={name}]", str(actuator[name]))
    page.select_option(f"{form} select[name=handedness]", actuator["handedness"])

    # a bad upload shows what the API said
    page.fill(f"{form} input[name=voltage_v]", "-1")
    page.click(f"{form} button[type=submit]")
    page.wait_for_selector("#upload-error:has-text('voltage_v')")
    assert page.locator("#experiments tbody tr[data-experiment-id]").count() == 0

    page.fill(f"{form} input[name=voltage_v]", str(metadata["voltage_v"]))
    page.click(f"{form} button[type=submit]")
    page.wait_for_selector("#upload-result:has-text('Uploaded')")
    assert page.locator("#upload-error").inner_text() == ""
    row = page.locator("#experiments tbody tr[data-experiment-id]")
    row.wait_for()
    page.wait_for_selector("#experiments tr[data-status=succeeded]", timeout=240_000)
    assert row.locator("progress").evaluate("p => p.value") == 1
    assert "100 %" in row.inner_text() and "succeeded" in row.inner_text()
    assert "web run" in row.inner_text() and "17.00" in row.inner_text()
    # the listing after the job finished brings its quality
    row.locator(".quality[data-quality=passed]").wait_for()

    # the experiment: stages, its runs, 3D view, figures, coefficients, downloads
    experiment_id = row.get_attribute("data-experiment-id")
    row.locator("a").click()
    page.wait_for_selector("#stages table[data-job-status=succeeded]")
    assert page.locator("#stages tbody tr").count() >= 6
    shown = page.locator("#runs-table tbody tr[data-shown=true]")
    shown.wait_for()
    assert page.locator("#runs-table tbody tr").count() == 1
    assert shown.get_attribute("data-current") == "true"
    assert shown.get_attribute("data-job-id") in page.locator("#results-run").inner_text()
    viewer = page.locator("#viewer")
    page.wait_for_selector("#viewer[data-state=ready]")
    assert problems == []
    canvas = viewer.locator("canvas")
    background = canvas.get_attribute("data-background")
    viewer.locator("button.play").click()  # pause
    duration = float(viewer.get_attribute("data-duration"))
    assert duration > 1.0
    shots = {}
    for t in (0.0, duration):
        viewer.locator("input[type=range]").evaluate(
            "(s, t) => { s.value = String(t); s.dispatchEvent(new Event('input')); }", t
        )
        frame_drawn(page)
        shots[t] = differing_pixels(canvas.screenshot(), background)
    area = shots[0.0].size
    for t, drawn in shots.items():
        assert drawn.sum() > 0.005 * area, f"at t = {t} s the canvas is mostly background"
    # the animation moves the helix: rest and final frames differ in many pixels
    assert (shots[0.0] ^ shots[duration]).sum() > 0.002 * area

    figures = page.locator(".figures figure")
    assert figures.count() == 3
    for name in ("trajectory", "shape", "sequence"):
        figure = page.locator(f"figure[data-figure={name}]")
        page.wait_for_selector(f"figure[data-figure={name}]:not([data-state=loading])")
        if any(p.startswith(f"{API}/experiments/{{experiment_id}}/figures") for p in operations):
            assert figure.get_attribute("data-state") == "loaded", figure.inner_text()
            assert figure.locator("img").evaluate("i => i.naturalWidth") > 100
        else:  # the route is not there yet: the page says so
            assert figure.get_attribute("data-state") == "missing"
            assert "not available" in figure.inner_text()

    page.wait_for_selector("#fit table[data-axis=z]")
    assert page.locator("#fit table.fit").count() == 3
    assert page.locator("#fit table[data-axis=x] tbody tr").count() == 6

    downloads = []
    page.on("download", lambda d: downloads.append(d))
    for count, (filename, (content_type, magic)) in enumerate(DOWNLOADS.items(), start=1):
        link = page.locator(f"#downloads a[data-download='{filename}']")
        with page.expect_response(lambda r: API in r.url and r.request.method == "GET") as got:
            link.click()
        response = got.value
        assert response.status == 200, (filename, response.url, response.text())
        assert response.headers["content-type"].startswith(content_type), filename
        for _ in range(100):  # the download event follows the response
            if len(downloads) == count:
                break
            page.wait_for_timeout(100)
        assert len(downloads) == count, f"no download of {filename}"
        download = downloads[-1]
        # named by the response's Content-Disposition where it has one
        assert Path(download.suggested_filename).suffix == Path(filename).suffix
        data = Path(download.path()).read_bytes()
        assert len(data) > 80, filename
        if magic is not None:
            assert data.startswith(magic), filename

    # the comparisons of the runs so far
    page.click("nav a[href='#/comparisons']")
    page.wait_for_selector("#comparisons tbody tr[data-diameter]")
    assert "17.00" in page.locator("#comparisons tbody").inner_text()
    comparison = page.locator("figure[data-figure=comparisons]")
    page.wait_for_selector("figure[data-figure=comparisons]:not([data-state=loading])")
    if {f"{API}/comparisons/figure.{{fmt}}", f"{API}/comparisons/figure.png"} & set(operations):
        assert comparison.get_attribute("data-state") == "loaded", comparison.inner_text()
    else:
        assert comparison.get_attribute("data-state") == "missing"

    # deleting asks first; declined, nothing goes; accepted, the experiment is gone
    page.goto(f"{server.url}/#/experiments/{experiment_id}")
    page.locator("#delete-experiment").wait_for()
    page.once("dialog", lambda dialog: dialog.dismiss())
    page.click("#delete-experiment")
    assert server.client.get(f"/experiments/{experiment_id}").status_code == 200
    page.once("dialog", lambda dialog: dialog.accept())
    page.click("#delete-experiment")
    page.wait_for_function("() => location.hash === '#/'")
    page.wait_for_selector("#experiments")
    assert page.locator(f"#experiments tr[data-experiment-id='{experiment_id}']").count() == 0
    assert server.client.get(f"/experiments/{experiment_id}").status_code == 404

    context.close()
    assert problems == []
    # the token never travels in a URL, every API call carries it (the one before it, the
    # wrong token), the page and its files need none, and nothing was asked of another host
    urls = [url for url, _ in requests]
    assert not [url for url in urls if server.token in url]
    api_calls = [bearer for url, bearer in requests if url.startswith(server.url + API)]
    assert api_calls[0] == "Bearer not-a-token"
    assert len(api_calls) > 20 and set(api_calls[1:]) == {f"Bearer {server.token}"}
    assert not [url for url, bearer in requests if "/static/" in url and bearer is not None]
    assert all(url.startswith((server.url, "blob:")) for url in urls), sorted(set(urls))


# -- the upload form's first frames: rig points, start tip, region of interest ----------------


def webm(source: Path, out: Path) -> Path:
    """``source`` re-encoded as VP9 in WebM (what a browser decodes itself), every frame with
    its time, at a quality the trackers do not notice."""
    av = pytest.importorskip("av")
    from fractions import Fraction

    from services.media.video import read_frames

    millisecond = Fraction(1, 1000)
    with av.open(str(out), "w") as container:
        stream = container.add_stream(
            "libvpx-vp9", rate=30, options={"crf": "12", "b:v": "0", "deadline": "realtime"}
        )
        for frame in read_frames(source):
            if frame.index == 0:
                height, width = frame.image.shape[:2]
                stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
                stream.time_base = stream.codec_context.time_base = millisecond
            encoded = av.VideoFrame.from_ndarray(frame.image, format="bgr24")
            encoded.pts, encoded.time_base = round(frame.t_s * 1000), millisecond
            for packet in stream.encode(encoded):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return out


def rig_truth(metadata: dict) -> dict[str, dict[str, np.ndarray]]:
    """Where each camera sees the clamp centre (the base frame's origin) and the rest tip."""
    from pipeline.actuator import Actuator
    from pipeline.calibration import cameras_from_metadata
    from pipeline.rig import rest_tip_mm

    cameras = cameras_from_metadata(metadata["cameras"])
    points = np.array([[0.0, 0.0, 0.0], rest_tip_mm(Actuator.from_dict(metadata["actuator"]))])
    return {
        name: dict(zip(("clamp", "tip"), camera.project(points), strict=True))
        for name, camera in cameras.items()
    }


def signed_in(browser, server, scale: float = 1, problems: list[str] | None = None):
    """A page at ``/`` past the token form, at device pixel ratio ``scale``; the page's
    errors from the start go into ``problems`` if given."""
    context = browser.new_context(
        viewport={"width": 1280, "height": 900}, device_scale_factor=scale
    )
    page = context.new_page()
    page.set_default_timeout(30_000)
    if problems is not None:
        page.on("pageerror", lambda e: problems.append(str(e)))
    page.goto(server.url + "/")
    page.fill("#token-form input[name=token]", server.token)
    page.click("#token-form button[type=submit]")
    page.wait_for_selector("#upload-form")
    return context, page


def fill_form(page, run: Path, cameras_file: Path) -> None:
    metadata = json.loads((run / "metadata.json").read_text())
    form = "#upload-form"
    page.set_input_files(f"{form} input[name=cameras_file]", cameras_file)
    page.fill(f"{form} input[name=label]", "clicked rig")
    page.fill(f"{form} input[name=voltage_v]", str(metadata["voltage_v"]))
    for name in ("outer_diameter_mm", "inner_radius_mm", "coils", "width_mm", "thickness_mm"):
        page.fill(f"{form} input[name={name}]", str(metadata["actuator"][name]))
    page.select_option(f"{form} select[name=handedness]", metadata["actuator"]["handedness"])


def on_page(page, view: str, uv) -> tuple[float, float]:
    """The page position (CSS px) of frame pixel ``uv`` of a view's canvas, from its box and
    zoom now."""
    canvas = page.locator(f".rig-view[data-view={view}] canvas")
    canvas.scroll_into_view_if_needed()
    box = canvas.bounding_box()
    width, height, zoom, origin_u, origin_v = canvas.evaluate(
        "c => [c.dataset.width, c.dataset.height, c.dataset.zoom, c.dataset.originU, "
        "c.dataset.originV].map(Number)"
    )
    # pixel centres at integers: pixel u spans [u - 0.5, u + 0.5]
    return (
        box["x"] + (uv[0] + 0.5 - origin_u) * box["width"] * zoom / width,
        box["y"] + (uv[1] + 0.5 - origin_v) * box["height"] * zoom / height,
    )


def click_frame(page, view: str, uv) -> None:
    page.mouse.click(*on_page(page, view, uv))


def drag_frame(page, view: str, start, end) -> None:
    page.mouse.move(*on_page(page, view, start))
    page.mouse.down()
    page.mouse.move(*on_page(page, view, end), steps=6)
    page.mouse.up()


def submitted(page, server) -> dict:
    """Submit the form; the stored experiment once its job has succeeded."""
    page.click("#upload-form button[type=submit]")
    page.wait_for_selector("#upload-result:has-text('Uploaded')")
    href = page.locator("#upload-result a").get_attribute("href")
    experiment = server.client.get(f"/experiments/{href.rsplit('/', 1)[1]}").json()
    job = server.wait(experiment["latest_job_id"], timeout=240)
    assert job["status"] == "succeeded", job
    return experiment


def assert_near(clicked, truth, what: str) -> None:
    error = float(np.hypot(*(np.asarray(clicked) - truth)))
    assert error <= 1.0, f"{what}: clicked {clicked}, truth {truth.round(2).tolist()}"


@pytest.fixture(scope="module")
def marker_run(tmp_path_factory) -> Path:
    return synth(tmp_path_factory.mktemp("marker"), 17.0, 1.5, "--duration-s", "3")


@pytest.fixture(scope="module")
def markerless_run(tmp_path_factory) -> Path:
    folder = synth(
        tmp_path_factory.mktemp("markerless"),
        17.0,
        1.5,
        "--duration-s",
        "3",
        "--method",
        "markerless",
    )
    webm(folder / "side.mp4", folder / "side.webm")
    return folder


def test_clicked_rig_points_and_region_reach_the_metadata(server, marker_run, browser):
    required("the built vendor folder (tools/web/build.py)", web.vendor_missing() is None)
    run = marker_run
    metadata = json.loads((run / "metadata.json").read_text())
    truth = rig_truth(metadata)
    context, page = signed_in(browser, server, scale=1)
    problems, previews = [], []
    page.on("pageerror", lambda e: problems.append(str(e)))
    page.on("request", lambda r: previews.append(r.url) if r.url.endswith("/previews") else None)
    fill_form(page, run, run / "metadata.json")
    rig = page.locator("#rig-points")
    assert "Choose the side video" in rig.locator("[data-view=side] .rig-say").inner_text()

    # what is no video is refused, by the browser and then by the server, saying so
    page.set_input_files("#upload-form input[name=side]", run / "metadata.json")
    page.wait_for_selector(".rig-view[data-view=side][data-state=error]")
    assert "not a video" in rig.locator("[data-view=side] .rig-say").inner_text()

    # MPEG-4 Part 2, which no browser decodes: both first frames come from the server
    page.set_input_files("#upload-form input[name=side]", run / "side.mp4")
    page.set_input_files("#upload-form input[name=iso]", run / "iso.mp4")
    for view in ("side", "iso"):
        page.wait_for_selector(f".rig-view[data-view={view}][data-state=ready]")
        assert rig.locator(f"[data-view={view}]").get_attribute("data-source") == "server"
        canvas = rig.locator(f"[data-view={view}] canvas")
        assert (canvas.get_attribute("data-width"), canvas.get_attribute("data-height")) == (
            "640",
            "480",
        )
    assert len(previews) == 3
    # the markerless start tip is not asked for with a marker
    assert rig.locator("[data-view=side] label[data-point=start]").is_hidden()

    side = rig.locator("[data-view=side]")
    assert "centre of the clamp" in side.locator(".rig-say").inner_text()
    click_frame(page, "side", (20, 20))  # a slip, undone
    assert side.get_attribute("data-step") == "tip"
    side.locator("button.undo").click()
    assert side.get_attribute("data-step") == "clamp"
    assert side.locator(".rig-readout li").count() == 0
    click_frame(page, "side", truth["side"]["clamp"])
    assert "tip of the strip at rest" in side.locator(".rig-say").inner_text()
    click_frame(page, "side", truth["side"]["tip"])
    assert side.get_attribute("data-step") == "done"
    drag_frame(page, "side", (150, 120), (580, 300))

    # half the points is refused by the page, saying what is missing
    page.click("#upload-form button[type=submit]")
    page.wait_for_selector("#upload-error:has-text('iso view has no clamp centre')")

    click_frame(page, "iso", truth["iso"]["clamp"])
    # zoomed in about the tip (the wheel keeps the pixel under the pointer), clicked there
    page.mouse.move(*on_page(page, "iso", truth["iso"]["tip"]))
    page.mouse.wheel(0, -1040)  # e^(1040 · 0.002) = 8 times
    canvas = rig.locator("[data-view=iso] canvas")
    page.wait_for_function("c => Number(c.dataset.zoom) > 7.9", arg=canvas.element_handle())
    click_frame(page, "iso", truth["iso"]["tip"])
    page.mouse.wheel(0, 3000)
    page.wait_for_function("c => c.dataset.zoom === '1'", arg=canvas.element_handle())
    drag_frame(page, "iso", (600, 440), (100, 60))  # dragged up and left: the same box
    iso = rig.locator("[data-view=iso]")
    assert iso.locator(".rig-readout li").count() == 3  # clamp, tip, region

    # the marks are drawn where clicked: the canvas differs from the bare frame there
    shot = canvas_pixels(iso.locator("canvas"))
    box = iso.locator("canvas").bounding_box()
    at = np.array(on_page(page, "iso", truth["iso"]["clamp"])) - (box["x"], box["y"])
    ring = shot[int(at[1]) - 9 : int(at[1]) + 10, int(at[0]) - 9 : int(at[0]) + 10]
    assert ((ring[..., 0] > 200) & (ring[..., 2] < 60)).any()  # cyan, on a grey bench

    stored = submitted(page, server)["metadata"]
    points = stored["base_points_px"]
    assert points["up"] == "side"
    for view in ("side", "iso"):
        for key in ("clamp", "tip"):
            assert_near(points[view][key], truth[view][key], f"{view} {key}")
    assert stored["roi_px"]["side"] == pytest.approx([150, 120, 580, 300], abs=1.0)
    assert stored["roi_px"]["iso"] == pytest.approx([100, 60, 600, 440], abs=1.0)
    assert stored["tracking"]["method"] == "marker"
    assert problems == []
    context.close()


def canvas_pixels(canvas) -> np.ndarray:
    """A canvas as it is on screen, BGR."""
    return cv2.imdecode(np.frombuffer(canvas.screenshot(), np.uint8), cv2.IMREAD_COLOR)


def test_markerless_start_tips_with_a_browser_decoded_view_at_double_density(
    server, markerless_run, browser, tmp_path
):
    required("the built vendor folder (tools/web/build.py)", web.vendor_missing() is None)
    run = markerless_run
    metadata = json.loads((run / "metadata.json").read_text())
    truth = rig_truth(metadata)
    start = metadata["tracking"]["initial_tip_px"]
    # the cameras file says markerless and no start tips: those are the clicks'
    cameras_file = tmp_path / "cameras.json"
    cameras_file.write_text(
        json.dumps({"cameras": metadata["cameras"], "tracking": {"method": "markerless"}})
    )
    context, page = signed_in(browser, server, scale=2)
    problems, previews = [], []
    page.on("pageerror", lambda e: problems.append(str(e)))
    page.on("request", lambda r: previews.append(r.url) if r.url.endswith("/previews") else None)
    fill_form(page, run, cameras_file)
    # the method follows the cameras file once it is read
    page.wait_for_function(
        "document.querySelector('#rig-points select[name=tracking_method]').value === 'markerless'"
    )

    # VP9 the browser decodes itself; MPEG-4 Part 2 goes to the server
    page.set_input_files("#upload-form input[name=side]", run / "side.webm")
    page.set_input_files("#upload-form input[name=iso]", run / "iso.mp4")
    rig = page.locator("#rig-points")
    for view, source in (("side", "browser"), ("iso", "server")):
        page.wait_for_selector(f".rig-view[data-view={view}][data-state=ready]")
        assert rig.locator(f"[data-view={view}]").get_attribute("data-source") == source
    assert len(previews) == 1
    canvas = rig.locator("[data-view=side] canvas")
    # the backing store is the on-screen box at two device pixels per CSS pixel
    backing = canvas.evaluate("c => [c.width, c.getBoundingClientRect().width]")
    assert backing[0] == pytest.approx(2 * backing[1], abs=1)

    for view in ("side", "iso"):
        click_frame(page, view, truth[view]["clamp"])
        click_frame(page, view, truth[view]["tip"])
        assert rig.locator(f"[data-view={view}]").get_attribute("data-step") == "start"
    # no start tips yet: the page says which are missing
    page.click("#upload-form button[type=submit]")
    page.wait_for_selector("#upload-error:has-text('start tip in both views')")
    click_frame(page, "side", start["side"])
    rig.locator("[data-view=iso] button.same").click()  # at rest: the tip clicked already
    drag_frame(page, "side", (200, 100), (600, 300))
    page.locator("#rig-points").screenshot(path=str(tmp_path / "form.png"))

    stored = submitted(page, server)["metadata"]
    for view in ("side", "iso"):
        for key in ("clamp", "tip"):
            assert_near(stored["base_points_px"][view][key], truth[view][key], f"{view} {key}")
        assert_near(stored["tracking"]["initial_tip_px"][view], np.array(start[view]), view)
    assert stored["tracking"]["method"] == "markerless"
    assert set(stored["roi_px"]) == {"side"} or stored["roi_px"].get("iso") is None
    assert stored["roi_px"]["side"] == pytest.approx([200, 100, 600, 300], abs=1.0)
    assert problems == []
    context.close()


def test_the_page_shows_each_experiments_quality(tmp_path, run, browser):
    """A run whose track failed the quality gates (its iso camera 6 mm off) and a good one of
    the same videos: a badge each in the list, the reasons on the experiment's page."""
    required("the built vendor folder (tools/web/build.py)", web.vendor_missing() is None)
    metadata = json.loads((run / "metadata.json").read_text())
    labels = {"good": "good run", "failed": "misplaced run"}
    with serve(tmp_path / "data") as server:
        posted = {}
        for name, label in labels.items():
            metadata["label"] = label
            if name == "failed":
                metadata["cameras"]["iso"]["t"][1] += 6.0
            response = server.post_experiment(run, metadata=json.dumps(metadata))
            assert response.status_code == 202, response.text
            posted[name] = response.json()
        for created in posted.values():
            assert server.wait(created["job_id"])["status"] == "succeeded"
        reasons = server.client.get(f"/experiments/{posted['failed']['experiment_id']}").json()[
            "quality"
        ]["reasons"]
        assert reasons and reasons[0].startswith("reprojection RMS")

        problems: list[str] = []
        context, page = signed_in(browser, server, problems=problems)

        rows = {
            name: page.locator(f"#experiments tr[data-experiment-id='{created['experiment_id']}']")
            for name, created in posted.items()
        }
        good = rows["good"].locator(".quality")
        failed = rows["failed"].locator(".quality")
        failed.wait_for()
        assert good.inner_text() == "quality passed" and good.get_attribute("title") is None
        assert failed.inner_text() == "quality failed"
        assert failed.get_attribute("title") == "\n".join(reasons)  # the reasons on hover

        rows["failed"].locator("a").click()
        quality = page.locator("#experiment-quality")
        quality.locator(".quality").wait_for()
        assert quality.locator(".quality").inner_text() == "quality failed"
        assert quality.locator("ul.quality-reasons li").all_inner_texts() == reasons
        assert "Left out of the models and comparisons" in quality.inner_text()

        page.goto(f"{server.url}/#/experiments/{posted['good']['experiment_id']}")
        page.locator("#experiment-quality .quality[data-quality=passed]").wait_for()
        assert page.locator("#experiment-quality").inner_text() == "quality passed"

        # the comparisons name the run they left out, and why
        page.click("nav a[href='#/comparisons']")
        left_out = page.locator(
            f"#excluded li[data-experiment-id='{posted['failed']['experiment_id']}']"
        )
        left_out.wait_for()
        assert "misplaced run" in left_out.inner_text() and reasons[0] in left_out.inner_text()
        # diameter, voltage, n
        assert page.locator("#comparisons tbody tr[data-diameter]").inner_text().split()[2] == "1"
        context.close()
    assert problems == []


def test_the_page_lists_every_page_of_experiments(tmp_path, browser):
    """Past the API's page of 100, the list follows each answer's Link to the next page: a lab
    with more runs than one page sees them all, newest first, as the API lists them."""
    required("the built vendor folder (tools/web/build.py)", web.vendor_missing() is None)
    from services.media.files import format_tip_csv
    from tests.test_imported_tracks import metadata, track_of

    track = format_tip_csv(*track_of(17.0, 1.5))
    with serve(tmp_path / "data") as server:
        jobs = []
        for k in range(103):
            posted = server.client.post(
                "/experiments",
                files={
                    "track": ("track.csv", track, "text/csv"),
                    "metadata": (None, metadata(17.0, 1.5, f"run {k}")),
                },
            )
            assert posted.status_code == 202, posted.text
            jobs.append(posted.json()["job_id"])
        for job in jobs:
            assert server.wait(job, poll_s=0.05)["status"] == "succeeded"
        first = server.client.get("/experiments")
        assert len(first.json()) == 100 and 'rel="next"' in first.headers["link"]
        listed = [e["experiment_id"] for e in first.json()]
        listed += [
            e["experiment_id"]
            for e in server.client.get(first.headers["link"].split(">")[0][1 + len(API) :]).json()
        ]
        assert len(listed) == 103

        problems: list[str] = []
        context, page = signed_in(browser, server, problems=problems)
        rows = page.locator("#experiments tbody tr[data-experiment-id]")
        page.wait_for_function(
            "n => document.querySelectorAll('#experiments tbody tr[data-experiment-id]')"
            ".length === n",
            arg=len(listed),
        )
        shown = rows.evaluate_all("rows => rows.map(r => r.dataset.experimentId)")
        assert shown == listed
        context.close()
    assert problems == []
