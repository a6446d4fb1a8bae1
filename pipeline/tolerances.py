"""Every numerical tolerance of the pipeline, in one frozen place (after trimesh's constants)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Tolerances:
    # -- kinematics ------------------------------------------------------------------------
    # stations whose steps all agree to this are evenly spaced (the phasor recurrence of the
    # backbone applies): ``np.linspace`` steps differ by a few ulps of 1
    even_stations_atol: float = 1e-15
    # relative Newton step at which the coil-count root of the fixed-length IK stops (the
    # convergence is quadratic: the step after it is below float resolution, and is taken)
    coil_root_rtol: float = 1e-12
    # Newton steps at most; quadratic convergence needs about 6 from the mean-radius start
    coil_root_iterations: int = 60
    # |t_r x t| below this (mm^2 per rad) means the cone generator is parallel to the tangent
    degenerate_cross: float = 1e-12
    # fewest coils a fixed-length shape may have (an out-of-reach tip is clamped to this)
    min_coils: float = 1e-6

    # -- meshes ----------------------------------------------------------------------------
    # largest turn of the tangent (and of the cross-section about it) between mesh stations
    mesh_max_turn_rad: float = math.radians(2.0)
    # largest vertex error that thinning the animated keyframes may cause, mm
    keyframe_max_error_mm: float = 0.01
    # doubled triangle area |(b - a) x (c - a)| below which a face has no normal (STL: 0), mm^2
    degenerate_face_mm2: float = 1e-12

    # -- parametric fit --------------------------------------------------------------------
    # a run's given voltage and its fit document's are one when they agree to this, relative:
    # both are the same metadata number, through float formatting at most
    voltage_match_rtol: float = 1e-9
    ci_level: float = 0.95
    # voltages equal to this many decimals (1 mV) count as one in the voltage model
    voltage_decimals: int = 3
    # singular values of the scaled basis below this fraction of the largest make the fit
    # rank-deficient: past a condition number of 1e12 fewer than 4 of 16 digits survive
    fit_rcond: float = 1e-12
    # an axis whose data deviates from its mean by less than this (RMS, mm) is flat; its R² is
    # 1 when the fit matches it that closely too, else 0 (never the 0/0 of the formula);
    # also the smallest loss scale of the robust fit, for data it matches exactly
    flat_axis_mm: float = 1e-9
    # onset detection: rest and noise come from the first max(samples, seconds) of the run,
    # at most a quarter of it
    onset_rest_min_samples: int = 10
    onset_rest_window_s: float = 0.5
    # the tip has left its rest when it stays this many noise σ away for that many samples
    onset_threshold_sigma: float = 5.0
    onset_persist_samples: int = 3
    # the onset is refined by a hinge fit to the motion up to this fraction of its largest
    # displacement, where a concave quadratic still matches a first-order step to well
    # under the noise
    onset_fit_reach: float = 0.5
    # the hinge's onset is searched on this many points per frame interval
    onset_grid_per_frame: int = 20
    # noise σ never taken below this (mm), so noise-free data still has a finite threshold
    onset_noise_floor_mm: float = 1e-6

    # -- vision ----------------------------------------------------------------------------
    # how far from orthonormal (max |RᵀR − I|) and from det +1 a rotation may be: a rotation
    # written to 7 decimals, as calibration files hold them, is one
    rotation_atol: float = 1e-6
    # a checkerboard calibration whose RMS reprojection error (per camera or stereo) is over
    # this is refused: corners found to a tenth of a pixel calibrate well under it
    calibration_max_rms_px: float = 1.0
    # fewest image pairs with the board found in both views; Zhang's method needs three views
    # of a plane for fx, fy, cx, cy, and the distortion wants more
    calibration_min_pairs: int = 3
    # a camera whose focal length comes out uncertain (1σ, relative) beyond this is refused:
    # a dozen well-tilted views give 0.1–0.5 %, views all alike several per cent
    calibration_max_focal_uncertainty: float = 0.02
    # cornerSubPix stops after this many iterations or a step below this, px
    corner_iterations: int = 100
    corner_eps_px: float = 1e-4
    # cornerSubPix's half-window as a fraction of the corner spacing (the window must not
    # reach the next corner), and its bounds, px
    corner_window_fraction: float = 0.4
    corner_window_min_px: int = 2
    corner_window_max_px: int = 11
    # undistorting pixels: OpenCV's default is 5 fixed iterations, which leaves a visible
    # error towards the corners of a distorted image; iterate until the step is below eps
    undistort_iterations: int = 50
    undistort_eps: float = 1e-12
    # Gauss–Newton steps of the reprojection error after the DLT; the DLT starts within a
    # fraction of a pixel, so two or three steps reach float resolution
    triangulation_iterations: int = 10
    triangulation_step_mm: float = 1e-10
    # a DLT solution whose homogeneous weight is below this (relative) is at infinity:
    # parallel rays, nothing to triangulate
    triangulation_min_weight: float = 1e-12
    # a camera nearer the actuator (the base frame's origin) than the first or farther than
    # the second is in other units: a lens 10 mm from a 17 mm spiral cannot see it whole,
    # and 10 m is past any bench; a calibration in metres puts cameras 0.1–1 "mm" away
    camera_min_distance_mm: float = 10.0
    camera_max_distance_mm: float = 10_000.0
    # quality gates of a triangulated track (docs/rest.md `quality`), which decide what enters
    # the science. The reprojection gate scales with the image: a fraction of the strip's
    # width at the tip's rest in pixels (25–30 px at 640×480 for the paper's spirals, twice
    # that at 1280×720), per method. Marker: a centroid is good to 0.1–0.3 px, a third of a
    # pixel through a codec, so 0.08 of the width (2 px at 640×480) leaves several times the
    # noise and still fails a marker captured by a same-coloured lead (rays tens of px
    # apart). Markerless: surfaces tracked within 1 % of the diameter reproject at 2.1–2.4 px
    # on blurred, flickering or shiny footage at 640×480 (issue 10); 0.16 of the width
    # (4 px) passes them, while a 2 % error (the target's limit) is 8–9 px of disagreement
    quality_rms_strip_fraction_marker: float = 0.08
    quality_rms_strip_fraction_markerless: float = 0.16
    # never below this, px: under a pixel the gate would measure the codec, not the tracker
    quality_rms_floor_px: float = 1.0
    # the fixed gate, px, where the image scale is not known (no actuator given)
    quality_max_rms_px: float = 2.0
    # issue 10's target for lost frames
    quality_max_lost_fraction: float = 0.05
    # the rig's sanity check: the track's first found tip may be this fraction of the outer
    # diameter (in pixels, at the rest tip) from where the rig puts the tip at rest. A strip
    # sagging a millimetre or two under its own weight stays well inside (6–12 % of 17 mm);
    # cameras in another world frame, or a base frame off by several millimetres, do not
    quality_rest_max_fraction_of_diameter: float = 0.25

    # -- calibration refinement (pipeline.refine) --------------------------------------------
    # σ of a tracked tip pixel, px: the marker tracker's 0.2–0.3 px, the markerless one's
    # 0.5–1 px; every residual is divided by its σ so that pixels, millimetres and priors
    # weigh alike
    refine_pixel_sigma_px: float = 0.5
    # robust loss on the pixel residuals (in σ), not on the priors: Cauchy is quadratic
    # within f_scale σ and its pull fades beyond, so a stretch of frames the tracker got
    # wrong does not drag the cameras (soft L1, whose pull stays, took a correct calibration
    # to its bounds around a quarter of the frames on a far blob)
    refine_loss: str = "cauchy"
    refine_loss_scale: float = 3.0
    # the tip at rest triangulates to the rest geometry within this, mm: x and y are the cut
    # spiral's and the clamp's (a tenth of a millimetre); z is loose, since a real strip sags
    # under its own weight at rest (the paper's Fig. 13: a millimetre or so)
    refine_rest_sigma_xy_mm: float = 0.1
    refine_rest_sigma_z_mm: float = 1.0
    # clicked clamp pixels (docs/rig-and-metadata.md base_points_px) are good to a couple of
    # pixels, and the
    # clamp centre is the origin to a couple of tenths of a millimetre
    refine_click_sigma_px: float = 2.0
    refine_clamp_sigma_mm: float = 0.2
    # the weak prior on each camera parameter: a few times what a decent checkerboard
    # calibration gets wrong (0.3°, 0.15 mm, 0.4 %), so the run, not the prior, decides
    # wherever it can; the prior only fixes what reprojection cannot see (the whole rig
    # turned, shifted or scaled)
    refine_prior_rotation_deg: float = 1.0
    refine_prior_translation_mm: float = 1.0
    refine_prior_focal: float = 0.02
    # bounds on the changes: past these the calibration is not slightly wrong but wrong, and
    # the rig wants calibrating again (or base_frame / base_points_px), not refining
    refine_max_rotation_deg: float = 3.0
    refine_max_translation_mm: float = 3.0
    refine_max_focal: float = 0.05
    # a focal length is refined only when the run determines it to this (1σ, relative) with
    # the poses marginalised: otherwise it trades against the camera's distance and the
    # fit moves it along noise
    refine_focal_max_sigma: float = 0.002
    # a direction of the cameras' parameters is determined by the run when its information
    # is this many times the prior's (its σ a third of the prior's or better); the
    # refinement is applied only when the relative pose's 5 directions (and each freed
    # focal's) are
    refine_min_information: float = 9.0
    # the prior on the directions the run does not determine is this many times the weak
    # prior's information: they stay where the given cameras put them
    refine_hold_weight: float = 1e4
    # applied only when the reprojection RMS improves by this much, px, and this fraction:
    # on a right calibration the fit of the noise takes off a few hundredths of a pixel
    refine_min_gain_px: float = 0.2
    refine_min_gain: float = 0.2
    # a frame whose reprojection error stays over this with the refined cameras (6 σ of a
    # tracked pixel) is one the tracker got wrong; past this share of such frames the
    # refinement is not applied, so that the reprojection gate still sees them
    refine_outlier_px: float = 3.0
    refine_max_outlier_fraction: float = 0.02
    # frames needed, at rest and in all; frames used at most (evenly spaced over the motion;
    # more add nothing but time)
    refine_min_frames: int = 20
    refine_min_rest_frames: int = 5
    refine_max_frames: int = 400
    refine_max_evaluations: int = 200

    # -- tracking --------------------------------------------------------------------------
    # marker: half-size of the search window around the predicted position once locked on,
    # px, to which the last frame's motion is added: a 5–8 px dot and a frame's change of
    # speed fit in it; a blob that still reaches its edge is looked for again in a wider one
    marker_window_px: int = 12
    # each lost frame multiplies a search window by this, until it covers the whole frame
    window_growth: float = 2.0
    # fewest pixels in the HSV range that count as a marker; smaller blobs are noise
    marker_min_area_px: int = 4
    # the centroid weighs each pixel by its chroma (max − min of B, G, R: proportional to the
    # marker's share of the pixel over a grey background) less this floor, grey levels, which
    # keeps noise and codec ringing around the dot out of it (0.17 px RMS through MPEG-4 with
    # it, 0.21 px without)
    marker_chroma_floor: float = 16.0
    # the blob is widened by this many px before weighing: the anti-aliased rim falls below
    # the HSV range but carries its share of the marker
    marker_rim_px: int = 2
    # weight of each new frame in the running mean of the marker's area
    marker_area_smoothing: float = 0.2
    # a blob (closed by 3×3) filling less than this share of the circle about its bounding
    # box is not the marker: a rendered dot through MPEG-4 fills 0.65–0.8, a long lead or a
    # cable under 0.2, a dot merged with the lead it rests on 0.35–0.45; a dot smeared by a
    # 1/60 s shutter through H.264 at crf 28 (1280×720, 60 fps) 0.72 or more (0.45–0.5
    # before ``marker_hue_slack``, its pixels of hue 177–179 cut off)
    marker_min_roundness: float = 0.45
    # a blob of the marker holds the pixels in its HSV range and those beside them whose hue
    # is at most this past it, OpenCV units (2°): H.264 at crf 28 turns a pure red's (hue 0)
    # pixels over a blue strip to hue 177–179, out of a 0–10 range, which cut a third off
    # the dot and moved its centroid 4 px
    marker_hue_slack: int = 4
    # nor is a blob under this share of the marker's running area (H.264's chroma speckle
    # beside a lead at 720p is 4–10 px, the marker 400–700 px)
    marker_min_area_share: float = 0.2
    # the first frames (the rest before the step, under half a second at 30 fps) give the
    # background model: pixels of the marker's colour in most of them, away from the tip,
    # are static and never the marker's
    marker_background_frames: int = 12
    # half-size of the first search about where the rig puts the tip at rest, px at 640×480
    # (scaled with the frame): a calibration off by 0.3° and 0.15 mm puts it 10–15 px away
    marker_rest_window_px: float = 40.0
    # and how far from it the marker may be found there, px at 640×480: farther, a round
    # piece of a lead between two turns of the strip is likelier than the marker (the
    # whole view is searched once the background is known)
    marker_rest_reach_px: float = 20.0
    # frames kept (crops about the rest tip) to revise once the marker is first seen whole,
    # clear of a lead of its colour it rested on: the rest and the first of the motion; as
    # many crops are kept of each still blob that may be the tip (``marker_max_suspects``)
    marker_history_frames: int = 150
    # when the first frames find no tip where the rig puts it at rest, the round static
    # blobs of the marker's colour (at most this many, the nearest it) may be the still tip:
    # the one that moves at least this far, px at 640×480, from where it stood (3–5 times
    # the centroid's noise on a still dot through H.264) at an area within this ratio of
    # its own (a blob that a passing strip hides in part shrinks) is the tip
    marker_max_suspects: int = 8
    marker_suspect_move_px: float = 1.0
    marker_suspect_area_ratio: float = 1.5
    # a disc of the marker's size that covers less than this share of it (with pixels of
    # static marker colour counting nothing) has not found it
    marker_min_cover: float = 0.2
    # fewest outline pixels clear of static ones a circle is fitted through, for a marker
    # partly hidden before its size is known: a quarter of a 5 px dot's outline
    marker_min_free_outline: int = 8
    # markerless: Lucas–Kanade window, px (odd), and pyramid levels above the full size;
    # the prediction from the last frame's motion leaves LK little to find, so one level
    # and a small window do, on crops small enough to cost less than decoding the frame
    lk_window_px: int = 15
    lk_levels: int = 1
    lk_iterations: int = 20
    lk_epsilon_px: float = 0.01
    # an LK step whose forward–backward error is over this is refused, px
    lk_fb_max_px: float = 0.5
    # how far the tip may be from its predicted position, px, beyond LK's own reach: sets
    # the size of the crops LK works on
    lk_margin_px: int = 12
    # markerless surface alignment (sizes in px for 640×480, scaled with the frame): half-size
    # of the template around the tip, and σ of the Gaussian that weighs it down away from
    # the tip: a strip end 25–35 px wide fits in it
    surface_half_px: int = 20
    surface_sigma_px: float = 10.0
    # the tip's surface is the pixels within this many grey levels of the tip's own level,
    # after a blur of this σ, and this many px around them (its outline): 4 levels is twice
    # the noise of the synthetic videos and a third of the step to the strip's other faces.
    # Over 17 synthetic runs (3 diameters, 3 voltages, 3 seeds, 10 s runs at 640×480 and
    # 1280×720) the settings here gave a 3D RMS of 0.73 % of the diameter on average, 1.14 %
    # at worst; 3 levels 0.89 % and 3.6 %, 5 levels 0.78 % and 1.27 %, a rim of 2 px 1.18 %
    # and 3.8 %
    surface_grey_levels: float = 4.0
    # the levels are grey plus this times the chroma: a grey strip and a green cutting mat
    # or a blue cable of its grey level are 60–80 chroma apart
    surface_chroma_weight: float = 1.0
    surface_blur_px: float = 1.0
    surface_rim_px: int = 3
    # Gauss–Newton steps of the alignment at most, and the step below which it stops, px
    surface_iterations: int = 20
    surface_epsilon_px: float = 1e-3
    # the surface is taken afresh from the frame once the aligned one correlates less than
    # this with it (weighted; 0.95 and 0.98 did a little worse on the runs above); a frame
    # whose alignment correlates less than the floor is not the tip (a covered tip measured
    # 0.3–0.6, the synthetic runs at least 0.9; on a cutting mat with a cable beside the tip
    # 0.7–0.8 while its outline's background changes under it: lost from the onset at 0.8)
    surface_renew_ncc: float = 0.97
    surface_min_ncc: float = 0.7
    # an alignment from where the surface's own pixels match (the tip jumped past the
    # alignment's reach on a textured bench) that stays within this many px of the match
    # (640×480) needs only this correlation: the outline's background changed under it
    # (0.6–0.7 measured at the voltage step on a cutting mat), and match and alignment agree
    surface_match_score: float = 0.5
    surface_match_px: float = 1.5
    surface_matched_ncc: float = 0.5
    # a still background (a cluttered bench) is left out of the surface's outline while the
    # tip moves faster than this, px per frame at 640×480: pixels that changed less than
    # this many grey levels since the last frame (noise σ 2–3 and the codec's ringing stay
    # under it, a moving edge does not), unless that leaves under this share of the weight
    surface_moving_px: float = 0.5
    surface_still_levels: float = 6.0
    surface_min_kept: float = 0.3
    # markerless with the strip's colour (read on its body behind the tip): the likeness of
    # a pixel to it falls off with this σ of the B, G, R distance (a flicker of 6 % moves a
    # grey strip 5 levels, a green cutting mat or a blue cable is 45–70 away); its
    # silhouette is aligned when its likeness covers between these shares of the surface's
    # Gaussian window in the first frame, else the levels are. The strip's end covers about
    # half of it at most (0.13–0.53 measured over 8.5–22 mm actuators, seeds, 640×480 and
    # 1280×720); a shiny strip's highlight at the tip read as its colour covers 0.01–0.04,
    # or 0.61–0.76 where the highlight has the bench's colour
    silhouette_colour_sigma: float = 20.0
    # the likeness is smoothed by a Gaussian of this σ, px at 640×480 (scaled with the frame:
    # 2.25 px at 1280×720, 3.4 at 1920×1080), over H.264's chroma, sampled at half the
    # resolution in blocks, that bleeds the bench's colour into the strip's outline. With
    # all conditions through H.264 at 60 fps, the tip's 3D RMS, % of OD, unsmoothed / 1.5 /
    # 2.0: 720p 17 mm seeds 0 and 1 6.6 / 0.59 / 0.53 and 10.9 / 0.81 / 0.61, 10.5 mm seed
    # 2 3.6 / 1.04 / 1.26, 1080p 1.0 / 0.47 / 0.47; 640×480 (MPEG-4), each condition
    # 0.27–0.45 unsmoothed, 0.39–0.50 at 1.5, 0.43–0.52 at 2.0: smoothing costs a little
    # where nothing bleeds
    silhouette_blur_px: float = 1.5
    silhouette_min_share: float = 0.08
    silhouette_max_share: float = 0.6
    # re-detection: template half-size, px, smallest normalised cross-correlation accepted,
    # and the half-size of the search window around the prediction once locked on, px
    template_half_px: int = 10
    template_min_score: float = 0.7
    template_window_px: int = 32

    # -- placing the rig (base_points_px: docs/rig-and-metadata.md) -------------------------
    # a point clicked in both views by hand is good to a pixel or two, but a slightly wrong
    # calibration (0.3°, 0.15 mm, 0.4 % of focal: what the triangulate stage's refinement is
    # for) makes the rays of one point miss each other by 5–15 px at 640×480; when the 3D
    # point nearest both rays reprojects further than this from either click, the two clicks
    # are of different points (or in swapped views), which are 100 px and more apart
    base_points_max_reprojection_px: float = 25.0
    # clamp and tip nearer each other than this share of the actuator's rest-tip distance
    # are one point clicked twice
    base_points_min_span: float = 0.02
    # the clicked clamp and tip may be this share nearer or further apart than the actuator's
    # geometry puts them (a strip sags and curls at rest by a few per cent, a click misses by
    # a pixel or two; a calibration in cm or inches is off by 10× or 25×)
    base_points_max_radius_error: float = 0.25
    # the smallest angle between the clamp–tip direction and the side camera's image-up (and
    # between the clicked plane and it): below it the up made orthogonal to x turns by
    # degrees for a pixel of click error
    base_points_min_up_angle_rad: float = math.radians(10.0)
    # a plane point nearer the clamp–tip line than this share of their distance leaves the
    # plane's normal to the clicks' noise
    base_points_min_plane_offset: float = 0.1
    # two cameras see something in common when one of these samples of the side camera's
    # view (a grid of n × n of its pixels, at depths geometric from 1 mm to 100 m, mm) falls
    # in front of the iso camera and inside its image: spaced finely enough to catch any
    # overlap a stereo rig that sees one actuator has
    common_view_grid: int = 17
    common_view_depths_mm: tuple[float, float, int] = (1.0, 1e5, 61)

    # -- the record (pipeline.record) ------------------------------------------------------
    # times closer than this are one frame's, s: a nanosecond, MCAP's resolution
    same_time_s: float = 1e-9


TOL = Tolerances()
