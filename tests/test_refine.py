"""Refining a slightly wrong calibration, and the quality gates, on runs ``helixlab synth``
renders and the trackers follow through real MP4 files (issue 10).

The 3D tip error is the RMS distance to truth.json's ``tip_mm`` over the frames with a 3D
tip, as a share of the outer diameter.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.actuator import Actuator
from pipeline.calibration import cameras_from_metadata
from pipeline.camera import Camera
from pipeline.refine import refine_cameras
from pipeline.rig import rest_scale_px_per_mm, rest_tip_mm
from pipeline.stages import TRIANGULATE, params_from_dict, run_triangulate
from pipeline.tolerances import TOL
from pipeline.triangulate import triangulate
from services import cli
from services.jobs.catalogue import stage_params, track_camera
from services.metadata import parse_metadata, stage_defaults

SEEDS = range(4)


@dataclasses.dataclass(frozen=True)
class Run:
    """A rendered, tracked run: its truth, cameras and the two views' pixel tracks."""

    folder: Path
    actuator: Actuator
    cameras: dict[str, Camera]
    defaults: dict
    documents: dict[str, dict]
    truth_mm: np.ndarray  # (N, 3) per side frame

    @property
    def diameter(self) -> float:
        return self.actuator.outer_diameter_mm

    def aligned(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame times and both views' pixels on one clock (the synthetic iso offset is 0)."""
        t = np.asarray(self.documents["side"]["t_s"])
        px = [
            np.array([p if p is not None else [math.nan] * 2 for p in self.documents[v]["px"]])
            for v in ("side", "iso")
        ]
        return t, px[0], px[1]

    def error_percent(self, tip_mm: np.ndarray) -> float:
        """3D tip RMS against the truth, % of the outer diameter, over frames with a tip."""
        tip = np.array(tip_mm, dtype=np.float64)
        seen = np.all(np.isfinite(tip), axis=1)
        e = np.linalg.norm(tip[seen] - self.truth_mm[seen], axis=1)
        return 100 * float(np.sqrt(np.mean(e**2))) / self.diameter

    def triangulate(self, cameras: dict[str, Camera]):
        _, side_px, iso_px = self.aligned()
        return triangulate(cameras["side"], cameras["iso"], side_px, iso_px)

    def clamp_clicks(self, seed: int) -> dict:
        """The clamp centre as a user clicks it: its true pixels, give or take a pixel."""
        rng = np.random.default_rng([seed, 99])
        return {
            view: {"clamp": self.cameras[view].project(np.zeros((1, 3)))[0] + rng.normal(0, 1, 2)}
            for view in ("side", "iso")
        }

    def stage(self, cameras: dict[str, Camera] | None = None, **params) -> dict:
        """The triangulate stage's track document, with these cameras and params."""
        given = dict(self.defaults["triangulate"], **params)
        if cameras is not None:
            docs = {v: c.to_dict() for v, c in cameras.items()}
            del docs["side"]["offset_s"]
            given["cameras"] = docs
        inputs = {f"{v}_track.json": json.dumps(self.documents[v]) for v in ("side", "iso")}
        out = run_triangulate(inputs, params_from_dict(TRIANGULATE.params, given), lambda f: None)
        return json.loads(out["track.json"])


def render(folder: Path, diameter: float, *extra: str) -> Run:
    argv = ["--outer-diameter-mm", str(diameter), "--voltage-v", "1.5", "--out", str(folder)]
    assert cli.main(["synth", *argv, "--duration-s", "4", *extra]) == 0
    metadata = parse_metadata((folder / "metadata.json").read_bytes())
    cameras = metadata.cameras.model_dump()
    defaults = stage_defaults(metadata, cameras)
    track = stage_params(defaults)["track"]
    documents = {
        view: track_camera(folder / f"{view}.mp4", view, track, lambda f: None)
        for view in ("side", "iso")
    }
    truth = json.loads((folder / "truth.json").read_text())
    return Run(
        folder=folder,
        actuator=Actuator.from_dict(truth["actuator"]),
        cameras=cameras_from_metadata(cameras),
        defaults=defaults,
        documents=documents,
        truth_mm=np.array([f["tip_mm"] for f in truth["frames"]]),
    )


@pytest.fixture(scope="module", params=[17.0, 8.5], ids=lambda d: f"{d:g}mm")
def run(request, tmp_path_factory) -> Run:
    return render(tmp_path_factory.mktemp("run"), request.param)


def perturbed(cameras: dict[str, Camera], seed: int) -> dict[str, Camera]:
    """What a decent checkerboard calibration still gets wrong, in seeded random directions:
    each camera turned 0.3° about its own centre, the centre moved 0.15 mm, the focal length
    off by 0.4 %."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, camera in cameras.items():
        axis, shift = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))
        R = cv2.Rodrigues(axis * math.radians(0.3))[0] @ camera.R
        K = camera.K.copy()
        K[[0, 1], [0, 1]] *= 1 + 0.004 * rng.choice([-1, 1])
        centre = camera.centre_mm + 0.15 * shift
        out[name] = dataclasses.replace(camera, K=K, R=R, t=-R @ centre)
    return out


# -- the refinement -------------------------------------------------------------------------


@pytest.mark.parametrize("seed", SEEDS)
def test_a_slightly_wrong_calibration_is_refined_to_half_a_percent(run, seed):
    """With the clamp clicked in both views, the target of issue 10."""
    wrong = perturbed(run.cameras, seed)
    before = run.triangulate(wrong)
    t, side_px, iso_px = run.aligned()
    refinement = refine_cameras(
        wrong, t, side_px, iso_px, run.actuator, base_points_px=run.clamp_clicks(seed)
    )
    after = run.triangulate(refinement.cameras)
    assert run.error_percent(before.tip_mm) > 0.8  # the error is real to begin with
    assert refinement.applied, refinement.reason
    assert refinement.rms_before_px == pytest.approx(before.reprojection_rms_px)
    assert refinement.rms_after_px == pytest.approx(after.reprojection_rms_px)
    assert after.reprojection_rms_px < 0.3 < before.reprojection_rms_px
    assert run.error_percent(after.tip_mm) <= 0.5
    assert "clamp" not in refinement.reason
    for view in ("side", "iso"):
        change = refinement.changes[view]
        assert 0 < change.rotation_deg < 1.0 and np.linalg.norm(change.translation_mm) < 1.0
        # a narrow view of a small motion does not tell a focal length from the camera's
        # distance: the focal lengths are held, and the report says how poorly determined
        assert not change.focal_freed and change.focal_percent == 0.0
        assert change.focal_sigma_percent > 100 * TOL.refine_focal_max_sigma


@pytest.mark.parametrize("seed", SEEDS)
def test_without_clicks_the_rest_tip_alone_still_takes_off_most_of_the_error(run, seed):
    """The rest tip alone fixes neither the rig's z (a strip sags at rest) nor its turn
    about the tip: what the given cameras say of those stays, and the rest goes."""
    wrong = perturbed(run.cameras, seed)
    t, side_px, iso_px = run.aligned()
    refinement = refine_cameras(wrong, t, side_px, iso_px, run.actuator)
    before, after = run.triangulate(wrong), run.triangulate(refinement.cameras)
    assert refinement.applied, refinement.reason
    assert after.reprojection_rms_px < 0.3
    assert run.error_percent(after.tip_mm) <= min(1.0, 0.7 * run.error_percent(before.tip_mm))
    # the report says what is left to the given cameras, and what would fix it
    assert "without the clamp clicked in both views (base_points_px)" in refinement.reason


def test_a_right_calibration_is_left_exactly_as_it_is(run):
    t, side_px, iso_px = run.aligned()
    for clicks in (None, run.clamp_clicks(0)):
        refinement = refine_cameras(
            run.cameras, t, side_px, iso_px, run.actuator, base_points_px=clicks
        )
        assert not refinement.applied
        assert "not a meaningful improvement" in refinement.reason
        assert all(refinement.cameras[v] is run.cameras[v] for v in ("side", "iso"))
        # what it would have changed is below the noise: the tips move by hundredths of a mm
        proposed = run.triangulate(refinement.proposed).tip_mm
        assert np.nanmax(np.abs(proposed - run.triangulate(run.cameras).tip_mm)) < 0.1


def test_a_calibration_far_off_is_not_refined(run):
    """Past the bounds the rig wants calibrating again, not refining."""
    wrong = dict(run.cameras)
    side = wrong["side"]
    R = cv2.Rodrigues(np.array([0.0, math.radians(15.0), 0.0]))[0] @ side.R
    wrong["side"] = dataclasses.replace(side, R=R, t=-R @ side.centre_mm)
    t, side_px, iso_px = run.aligned()
    refinement = refine_cameras(wrong, t, side_px, iso_px, run.actuator)
    assert not refinement.applied
    assert "bound" in refinement.reason or "did not converge" in refinement.reason
    assert refinement.cameras["side"] is wrong["side"]


def test_a_still_tip_is_not_refined(run):
    t, side_px, iso_px = run.aligned()
    still = np.repeat(side_px[:1], len(t), axis=0), np.repeat(iso_px[:1], len(t), axis=0)
    refinement = refine_cameras(perturbed(run.cameras, 0), t, *still, run.actuator)
    assert not refinement.applied and refinement.reason.startswith("no rest to anchor")
    assert math.isnan(refinement.rms_after_px) and refinement.changes == {}


def test_the_stage_records_the_refinement_and_can_be_switched_off(run):
    wrong = perturbed(run.cameras, 1)
    refined = run.stage(wrong)
    report = refined["calibration_refinement"]
    assert report["applied"] and report["rms_after_px"] < 0.3 < report["rms_before_px"]
    assert set(report["changes"]) == {"side", "iso"}
    for change in report["changes"].values():
        assert set(change) >= {"rotation_deg", "translation_mm", "focal_percent", "focal_freed"}
    assert cameras_from_metadata(report["cameras"])["iso"].K[0, 0] > 0
    tips = [f["tip_mm"] or [math.nan] * 3 for f in refined["frames"]]
    assert run.error_percent(np.array(tips, dtype=float)) <= 1.0
    assert refined["quality"]["reprojection_rms_px"] == pytest.approx(report["rms_after_px"])

    off = run.stage(wrong, refine=False)
    assert off["calibration_refinement"] == {
        "applied": False,
        "reason": "switched off (params.triangulate.refine: false)",
    }
    assert off["quality"]["reprojection_rms_px"] == pytest.approx(report["rms_before_px"])
    # the refinement is the stage's output, and its switch part of the cache key
    params = params_from_dict(TRIANGULATE.params, run.defaults["triangulate"])
    digests = {"side_track.json": "a", "iso_track.json": "b"}
    assert TRIANGULATE.cache_key(params, digests) != TRIANGULATE.cache_key(
        dataclasses.replace(params, refine=False), digests
    )


def test_refine_false_over_http_shape_is_a_valid_override(run):
    """``POST .../runs {"params": {"triangulate": {"refine": false}}}`` takes this path."""
    params = stage_params(run.defaults, {"triangulate": {"refine": False}})["triangulate"]
    assert params.refine is False and params.actuator == run.defaults["triangulate"]["actuator"]
    with pytest.raises(ValueError, match=r"params\.triangulate\.refine must be true or false"):
        stage_params(run.defaults, {"triangulate": {"refine": "no"}})


# -- the gates ------------------------------------------------------------------------------


def gates(document: dict) -> dict[str, dict]:
    return {g["name"]: g for g in document["quality"]["gates"]}


def test_a_right_run_passes_every_gate(run):
    document = run.stage()
    quality = document["quality"]
    assert quality["passed"] and quality["reasons"] == []
    assert set(gates(document)) == {
        "reprojection_rms_px",
        "lost_fraction",
        "rest_tip_side_px",
        "rest_tip_iso_px",
    }
    assert all(g["passed"] for g in quality["gates"])
    # the shape SPEC §6 fixes is all still there
    assert {"reprojection_rms_px", "lost_fraction", "passed", "reasons"} <= set(quality)


def test_a_wrongly_placed_rig_fails_the_sanity_gate_with_both_pixels(run):
    """Both cameras as if the actuator stood 5 mm further along x than it does."""
    shift = np.array([5.0, 0.0, 0.0])
    moved = {v: dataclasses.replace(c, t=c.t - c.R @ shift) for v, c in run.cameras.items()}
    document = run.stage(moved)
    quality = document["quality"]
    assert not quality["passed"]
    assert not gates(document)["rest_tip_side_px"]["passed"]
    expected = moved["side"].project(rest_tip_mm(run.actuator)[None])[0]
    tracked = run.documents["side"]["px"][0]
    reason = next(r for r in quality["reasons"] if r.startswith("side:"))
    assert reason == (
        f"side: the tip at rest is expected at ({expected[0]:.0f}, {expected[1]:.0f}) px from "
        f"the rig, tracked at ({tracked[0]:.0f}, {tracked[1]:.0f}) px; is the rig placed right?"
    )
    assert not document["calibration_refinement"]["applied"]


def jumped(run: Run, fraction_of_diameter: float) -> dict[str, dict]:
    """The iso track caught by a far blob for a third of the motion: its pixels moved by
    ``fraction_of_diameter`` of the outer diameter in that view."""
    iso = json.loads(json.dumps(run.documents["iso"]))
    scale = rest_scale_px_per_mm(run.actuator, run.cameras)["iso"]
    jump = fraction_of_diameter * run.diameter * scale
    n = len(iso["px"])
    for k in range(n // 2, n // 2 + n // 4):
        iso["px"][k] = [iso["px"][k][0] + jump, iso["px"][k][1]]
    return {"side": run.documents["side"], "iso": iso}


def test_a_jump_to_a_far_blob_fails_the_reprojection_gate(run):
    broken = dataclasses.replace(run, documents=jumped(run, 0.3))
    document = broken.stage()
    assert not gates(document)["reprojection_rms_px"]["passed"]
    assert any(r.startswith("reprojection RMS") for r in document["quality"]["reasons"])
    # the refinement does not fit the cameras around the frames the tracker got wrong
    report = document["calibration_refinement"]
    assert not report["applied"], report["reason"]


def test_markerless_has_a_wider_reprojection_gate_than_marker(run):
    marker = gates(run.stage(method="marker"))["reprojection_rms_px"]["threshold"]
    markerless = gates(run.stage(method="markerless"))["reprojection_rms_px"]["threshold"]
    assert markerless == pytest.approx(2 * marker)
    fixed = gates(run.stage(max_rms_px=0.01))["reprojection_rms_px"]
    assert fixed["threshold"] == 0.01 and not fixed["passed"]


def test_the_verdicts_do_not_depend_on_the_image_size(tmp_path):
    """The same run at 640×480 and at 1280×720: the gates scale with the image."""
    small = render(tmp_path / "small", 17.0)
    large = render(tmp_path / "large", 17.0, "--size", "1280x720")

    def strip_px(run: Run) -> float:
        scale = rest_scale_px_per_mm(run.actuator, run.cameras)
        return run.actuator.width_mm * (scale["side"] + scale["iso"]) / 2

    ratio = strip_px(large) / strip_px(small)
    assert ratio > 1.4
    verdicts = {}
    for name, run in (("small", small), ("large", large)):
        clean, far = run.stage(), dataclasses.replace(run, documents=jumped(run, 0.05)).stage()
        verdicts[name] = [
            {g["name"]: g["passed"] for g in document["quality"]["gates"]}
            for document in (clean, far)
        ]
        verdicts[name + " thresholds"] = gates(clean)["reprojection_rms_px"]["threshold"]
    assert verdicts["small"] == verdicts["large"]
    assert all(verdicts["small"][0].values())
    assert not verdicts["small"][1]["reprojection_rms_px"]
    assert verdicts["large thresholds"] == pytest.approx(ratio * verdicts["small thresholds"])


def test_markerless_tracks_are_not_refined_from(tmp_path):
    """A markerless tip is the strip's end as each view sees it: on a right calibration the
    views disagree by a pixel or two, which a refinement would take for a calibration error
    (it moved the cameras 0.6 mm and the tips 0.25 mm on this run)."""
    run = render(tmp_path, 8.5, "--method", "markerless", "--noise", "2")
    document = run.stage()
    report = document["calibration_refinement"]
    assert not report["applied"] and report["reason"].startswith("markerless tips are")
    tips = np.array([f["tip_mm"] or [math.nan] * 3 for f in document["frames"]], dtype=float)
    assert run.error_percent(tips) <= 2.0
    assert document["quality"]["passed"], document["quality"]


def test_the_track_response_model_carries_the_gates_and_the_refinement(run):
    """``GET .../track`` documents what the stage writes (api.schemas.TrackOut)."""
    from api.schemas import TrackOut

    for document in (run.stage(perturbed(run.cameras, 2)), run.stage(refine=False)):
        out = TrackOut.model_validate(document).model_dump(mode="json")
        assert out["quality"]["gates"] == document["quality"]["gates"]
        assert (
            out["calibration_refinement"]["applied"]
            == (document["calibration_refinement"]["applied"])
        )


def test_a_lab_run_with_clicks_and_a_slightly_wrong_calibration_meets_the_target(tmp_path):
    """End to end as a lab does it: `helixlab track` with a slightly wrong calibration and the
    clamp and rest tip clicked in both views (SPEC §5 base_points_px, what the web page's form
    fills in): the base frame placed from the clicks, the calibration refined from the run."""
    run = render(tmp_path / "run", 17.0)
    truth_cameras = run.cameras
    wrong = perturbed(truth_cameras, 1)
    rng = np.random.default_rng(7)
    rest = rest_tip_mm(run.actuator)
    clicks = {
        view: {
            # clicked on the real images, which the true cameras made
            name: (truth_cameras[view].project(point[None])[0] + rng.normal(0, 0.5, 2)).tolist()
            for name, point in (("clamp", np.zeros(3)), ("tip", rest))
        }
        for view in ("side", "iso")
    }
    metadata = json.loads((run.folder / "metadata.json").read_text())
    docs = {view: camera.to_dict() for view, camera in wrong.items()}
    del docs["side"]["offset_s"]
    metadata["cameras"] = docs
    metadata["base_points_px"] = {**clicks, "up": "side"}
    (tmp_path / "metadata.json").write_text(json.dumps(metadata))
    out = tmp_path / "out"
    code = cli.main(
        [
            "track",
            "--side",
            str(run.folder / "side.mp4"),
            "--iso",
            str(run.folder / "iso.mp4"),
            "--metadata",
            str(tmp_path / "metadata.json"),
            "--out",
            str(out),
        ]
    )
    assert code == 0
    document = json.loads((out / "track.json").read_text())
    assert document["calibration_refinement"]["applied"], document["calibration_refinement"]
    assert document["quality"]["passed"], document["quality"]["reasons"]
    assert document["quality"]["reprojection_rms_px"] < 2.0
    tips = np.array(
        [
            f["tip_mm"] if f["tip_mm"] and None not in f["tip_mm"] else [np.nan] * 3
            for f in document["frames"]
        ],
        dtype=np.float64,
    )
    assert run.error_percent(tips) <= 0.5
