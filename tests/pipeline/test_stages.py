"""Golden digests: each stage's outputs for one fixed run, recorded with the stage's version.

A stage's cache key is its name, version, params and input digests — not its code — so a
change that alters what a stage writes for the same inputs, without bumping its version,
would let the cache serve the old outputs beside the new ones as if they were the same.
These tests run the whole job's stages, in order, on a short rendered run and compare every
output's sha256 with ``golden_stages.json``, which records each stage's cache key with them.
Other bytes under the recorded cache key — the same version, params and inputs — are the
fault the cache cannot see: bump the stage's version. A stage whose key changed (a bumped
version, or other inputs from a stage before it) asks for the table to be written again::

    python -m tests.pipeline.test_stages --update

The bytes also depend on the libraries that encode them (the renderer's and the record's
codecs, matplotlib's rasteriser), so the table records their versions; under other versions
the comparison skips, and fails under CI, where the registries give the recorded ones.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
from collections.abc import Mapping
from pathlib import Path

import pytest

GOLDEN = Path(__file__).with_name("golden_stages.json")
#: the libraries whose encoders put bytes into some stage's outputs
LIBRARIES = ("numpy", "scipy", "opencv-python-headless", "av", "matplotlib", "mcap", "trimesh")
#: the run the table is recorded for: 1.5 s of the 17 mm actuator at 1.5 V, 20 fps
RUN = ("--outer-diameter-mm", "17", "--voltage-v", "1.5", "--duration-s", "1.5", "--fps", "20")


def library_versions() -> dict[str, str]:
    from importlib import metadata

    return {name: metadata.version(name) for name in LIBRARIES}


def render(folder: Path) -> Path:
    """The fixed run's videos and metadata, written by ``helixlab synth``."""
    from services.cli import main

    assert main(["synth", *RUN, "--out", str(folder)]) == 0
    return folder


def stage_outputs(folder: Path, stages=None) -> dict[str, dict[str, str]]:
    """Every stage's outputs for the run in ``folder``, as sha256s, stage by stage.

    ``stages`` replaces the job's stage list (a test hands in a changed stage).
    """
    from pipeline.stages import VIDEO_INPUTS
    from services.jobs.catalogue import PIPELINE, stage_params
    from services.metadata import cameras_in_base_frame, parse_metadata, stage_defaults

    metadata = parse_metadata((folder / "metadata.json").read_bytes())
    cameras, _ = cameras_in_base_frame(metadata, metadata.cameras.model_dump())
    params = stage_params(stage_defaults(metadata, cameras))
    artifacts: dict[str, object] = {
        "side.video": str(folder / "side.mp4"),
        "iso.video": str(folder / "iso.mp4"),
    }
    digests = {}
    for stage in stages or PIPELINE:
        inputs = {name: artifacts[name] for name in stage.inputs}
        outputs = stage.run(inputs, params[stage.name], lambda fraction: None)
        if stage.deferred:  # made on first request, but the same bytes are owed
            outputs.update(stage.make(inputs, params[stage.name], stage.deferred))
        artifacts.update(outputs)
        input_digests = {
            name: hashlib.sha256(
                Path(value).read_bytes() if name in VIDEO_INPUTS else value
            ).hexdigest()
            for name, value in inputs.items()
        }
        digests[stage.name] = {
            "version": stage.version,
            "cache_key": stage.cache_key(params[stage.name], input_digests),
            "outputs": {name: hashlib.sha256(data).hexdigest() for name, data in outputs.items()},
        }
    return digests


def differences(golden: Mapping, got: Mapping) -> list[str]:
    """What ``got`` changes against ``golden`` without a version bump, and the bumps."""
    found = []
    for name, stage in got.items():
        recorded = golden.get(name)
        if recorded is None:
            found.append(f"stage {name} is not in {GOLDEN.name}: write the table again")
        elif recorded["cache_key"] != stage["cache_key"]:
            why = (
                f"is version {stage['version']}, the table has {recorded['version']}"
                if recorded["version"] != stage["version"]
                else "has other params or inputs than the table's"
            )
            found.append(f"stage {name} {why}: write the table again")
        else:
            changed = sorted(
                output
                for output in set(recorded["outputs"]) | set(stage["outputs"])
                if recorded["outputs"].get(output) != stage["outputs"].get(output)
            )
            if changed:
                found.append(
                    f"stage {name} version {stage['version']} now writes other bytes for"
                    f" {', '.join(changed)} under the same cache key: bump its version"
                )
    return found


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return render(tmp_path_factory.mktemp("golden"))


@pytest.fixture(scope="module")
def golden():
    table = json.loads(GOLDEN.read_text())
    if table["libraries"] != library_versions():
        reason = (
            f"{GOLDEN.name} was recorded under {table['libraries']}, these are"
            f" {library_versions()}: python -m tests.pipeline.test_stages --update"
        )
        if os.environ.get("CI"):
            pytest.fail(reason)
        pytest.skip(reason)
    return table["stages"]


@pytest.fixture(scope="module")
def outputs(run):
    return stage_outputs(run)


def test_every_stage_writes_the_recorded_bytes_under_its_recorded_version(golden, outputs):
    assert sorted(outputs) == sorted(golden)
    assert differences(golden, outputs) == []


def test_a_changed_output_without_a_version_bump_fails_and_a_bump_asks_for_the_table(run, golden):
    from pipeline.stages import FIT
    from services.jobs.catalogue import PIPELINE

    def louder_fit(inputs, params, progress):
        outputs = FIT.run(inputs, params, progress)
        document = json.loads(outputs["fit.json"])
        document["note"] = "the same fit, written with one field more"
        return {**outputs, "fit.json": json.dumps(document).encode()}

    changed = dataclasses.replace(FIT, run=louder_fit)
    before_fit = PIPELINE[: PIPELINE.index(FIT)]
    stages = (*before_fit, changed)
    found = differences(golden, stage_outputs(run, stages))
    assert found == [
        f"stage fit version {FIT.version} now writes other bytes for fit.json under the same"
        " cache key: bump its version"
    ]

    bumped = dataclasses.replace(changed, version=FIT.version + 1)
    stages = (*before_fit, bumped)
    found = differences(golden, stage_outputs(run, stages))
    assert found == [
        f"stage fit is version {FIT.version + 1}, the table has {FIT.version}:"
        " write the table again"
    ]


def test_other_inputs_from_an_earlier_stage_ask_for_the_table_not_for_a_bump(golden):
    from pipeline.stages import FIT

    recorded = golden[FIT.name]
    other = {**recorded, "cache_key": "0" * 64, "outputs": {"fit.json": "1" * 64}}
    assert differences(golden, {FIT.name: other}) == [
        "stage fit has other params or inputs than the table's: write the table again"
    ]


def update() -> None:
    """Write ``golden_stages.json`` for this checkout's stages and libraries."""
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        stages = stage_outputs(render(Path(folder)))
    table = {"run": list(RUN), "libraries": library_versions(), "stages": stages}
    GOLDEN.write_text(json.dumps(table, indent=2, sort_keys=True) + "\n")
    versions = ", ".join(f"{name} v{stage['version']}" for name, stage in stages.items())
    print(f"wrote {GOLDEN.name}: {versions}")


if __name__ == "__main__":
    if sys.argv[1:] != ["--update"]:
        sys.exit("usage: python -m tests.pipeline.test_stages --update")
    update()
