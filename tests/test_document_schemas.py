"""The API's response models (``api/schemas.py``) against the documents the stages write.

``GET .../track``, ``.../fit`` and ``.../reconstruction`` serve the stored files as they are;
the pydantic models only describe them in the OpenAPI document, so nothing but this test
stops the two from drifting apart.
"""

from __future__ import annotations

import dataclasses
import json

import pytest

from api import schemas
from pipeline.actuator import Actuator
from pipeline.fit import AXES, fit_trajectory
from pipeline.model import FRAME_FIELDS, ReconstructionDocument, reconstruct
from pipeline.serialize import canonical_json
from pipeline.stereo import TrackDocument, TrackFrame
from pipeline.synthetic import StepResponse, tip_track

#: fields of a document that its response model leaves out, each with its reason
UNDESCRIBED = {
    # an imported track's provenance (services.media.tracks); the experiment's ``imported`` says it
    TrackDocument: {"imported"},
}


def fields(cls) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def described(model) -> set[str]:
    return set(model.model_fields)


@pytest.fixture(scope="module")
def run():
    actuator = Actuator(outer_diameter_mm=17.0, width_mm=1.0)
    t_s, tip, _ = tip_track(actuator, StepResponse(), duration_s=3.0)
    fit = fit_trajectory(t_s, tip, voltage_v=1.5)
    assert fit, fit.reason
    reconstruction = ReconstructionDocument.of(reconstruct(tip, actuator), t_s, actuator)
    return json.loads(canonical_json(fit.to_dict())), json.loads(
        canonical_json(reconstruction.to_dict())
    )


def test_the_track_models_have_the_track_documents_fields():
    assert described(schemas.TrackFrame) == fields(TrackFrame)
    assert described(schemas.TrackOut) == fields(TrackDocument) - UNDESCRIBED[TrackDocument]


def test_the_fit_model_has_the_fit_documents_keys(run):
    fit, _ = run
    assert described(schemas.FitOut) == set(fit)
    for name, model in schemas.FitOut.model_fields.items():
        if model.annotation in (schemas.XYZ, schemas.CoefficientsXYZ, schemas.IntervalsXYZ):
            assert set(fit[name]) == set(AXES) == described(model.annotation), name
    schemas.FitOut.model_validate(fit)


def test_the_reconstruction_model_has_the_reconstruction_documents_keys(run):
    _, reconstruction = run
    assert described(schemas.ReconstructionOut) == set(reconstruction)
    assert described(schemas.ReconstructionFrame) == set(FRAME_FIELDS)
    schemas.ReconstructionOut.model_validate(reconstruction)


def test_a_track_document_reads_back_to_the_same_bytes():
    document = {
        "frames": [
            TrackFrame(0.0, (8.0, 0.0, 0.0), (1.0, 2.0), (3.0, 4.0), 0.2, 0.9).to_dict(),
            TrackFrame(
                0.1, (7.9, None, -0.1), (1.5, 2.5), None, None, 0.0, side_only=True
            ).to_dict(),
            TrackFrame(0.2, None, lost=True).to_dict(),
        ],
        "iso_offset_s": 0.05,
        "iso_offset_estimated": False,
        "quality": {"passed": True, "reasons": [], "lost_fraction": 1 / 3},
        "timestamps_source": {"side": "container", "iso": None},
    }
    read = TrackDocument.from_dict(json.loads(canonical_json(document)))
    assert canonical_json(read.to_dict()) == canonical_json(document)
    schemas.TrackOut.model_validate(
        read.to_dict() | {"quality": {**document["quality"], "reprojection_rms_px": 0.2}}
    )
    t_s, tips = read.tips(whole=True)
    assert t_s.tolist() == [0.0] and tips.tolist() == [[8.0, 0.0, 0.0]]
