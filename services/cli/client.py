"""``helixlab submit`` and ``helixlab get``: the service's REST API from the command line,
through ``helixlab.client`` (``docs/rest.md``)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from services.cli.parser import EXIT_QUALITY_FAILED, add_command

EXIT_JOB_FAILED = 1


class Refused(ValueError):
    """Bad input or a refusal of the service: ``helixlab``'s one line on stderr, exit 2.

    A ValueError, which the command line reports as it does ``services.media.files.InputError``;
    not that class itself, whose module loads numpy, so that ``helixlab --help`` stays quick.
    """


def _client(args: argparse.Namespace):
    from helixlab.client import Client
    from services.settings import ClientSettings

    # the environment is the fallback; a token on the command line wins
    settings = ClientSettings()
    url = args.url or settings.url
    token = args.token or settings.token
    if not url:
        raise Refused("no service: --url URL or HELIXLAB_URL")
    if not token:
        raise Refused("no token: --token T or HELIXLAB_TOKEN (helixlab token create)")
    return Client(url, token)


class _JobProgress:
    """A bar from the job's stages on a terminal; a line per stage change otherwise."""

    def __init__(self) -> None:
        from services.cli.progress import Bar

        self.bar = Bar("queued")
        self.seen: dict[str, str] = {}

    def __call__(self, job: dict[str, Any]) -> None:
        stages = job.get("stages", [])
        if self.bar.enabled:
            done = sum(1.0 if s["status"] == "succeeded" else s["progress"] for s in stages)
            running = [s["name"] for s in stages if s["status"] == "running"]
            label = running[0] if running else job["status"]
            self.bar.update(done / max(len(stages), 1), label)
            return
        for stage in stages:
            if stage["status"] != self.seen.get(stage["name"], "pending"):
                self.seen[stage["name"]] = stage["status"]
                hit = " (cached)" if stage.get("cache_hit") else ""
                print(f"{stage['name']}: {stage['status']}{hit}", file=sys.stderr, flush=True)

    def close(self) -> None:
        self.bar.close()


def run_submit(args: argparse.Namespace) -> int:
    """Upload a run; with ``--wait`` the exit status is the job's."""
    from helixlab.client import HelixlabError

    videos = args.side is not None or args.iso is not None
    if videos == (args.recording is not None) or (videos and None in (args.side, args.iso)):
        raise Refused("give --side and --iso (two videos) or --recording (one MCAP)")
    for part, path in (("side", args.side), ("iso", args.iso), ("recording", args.recording)):
        if path is not None and not path.is_file():
            raise Refused(f"{part} {path}: no such file")
    try:
        metadata = json.loads(args.metadata.read_text(encoding="utf-8"))
    except OSError as e:
        raise Refused(f"cannot read metadata {args.metadata}: {e.strerror}") from None
    except ValueError as e:
        raise Refused(f"metadata {args.metadata} is not valid JSON: {e}") from None
    with _client(args) as client:
        try:
            submitted = client.submit(
                args.side,
                args.iso,
                metadata,
                recording=args.recording,
                idempotency_key=args.idempotency_key,
            )
            answer: dict[str, Any] = {
                "experiment_id": submitted.experiment_id,
                "job_id": submitted.job_id,
            }
            if not args.wait:
                print(json.dumps(answer))
                return 0
            progress = _JobProgress()
            try:
                job = client.wait(submitted.job_id, progress=progress)
            finally:
                progress.close()
            answer["status"] = job["status"]
            if job["status"] == "failed":
                print(json.dumps(answer))
                print(f"helixlab submit: job failed: {job['error']}", file=sys.stderr)
                return EXIT_JOB_FAILED
            passed = client.quality_passed(submitted.experiment_id)
            answer["quality_passed"] = passed
            print(json.dumps(answer))
            if not passed:
                reasons = client.track(submitted.experiment_id)["quality"]["reasons"]
                print(
                    f"helixlab submit: the track failed the quality gates: {'; '.join(reasons)}",
                    file=sys.stderr,
                )
                return EXIT_QUALITY_FAILED
            return 0
        except HelixlabError as e:
            raise Refused(str(e)) from None


def run_get(args: argparse.Namespace) -> int:
    """Save every result of an experiment, named after the run."""
    from helixlab.client import HelixlabError

    with _client(args) as client:
        try:
            written = client.get_all(args.experiment, args.out)
        except HelixlabError as e:
            raise Refused(str(e)) from None
        except OSError as e:
            raise Refused(f"cannot write to {args.out}: {e.strerror}") from None
    for path in written.values():
        print(path)
    return 0


def add_parsers(commands: Any) -> None:
    def service(parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "--url", default=None, help="the service's URL (default: $HELIXLAB_URL)"
        )
        parser.add_argument("--token", default=None, help="an API token (default: $HELIXLAB_TOKEN)")

    submit = add_command(
        commands,
        "submit",
        run_submit,
        help="upload a run to a service",
        description="Upload two videos (or one MCAP recording) with their metadata to a "
        "helixlab service and print {experiment_id, job_id} as JSON. With --wait, follow the "
        "job (a progress bar on a terminal, a line per stage otherwise); exit status 0 when it "
        "succeeded, 1 when it failed (its error on stderr), 3 when it succeeded but the "
        "track failed the quality gates, 2 for bad input or a refusal of the service. "
        "See docs/rest.md.",
    )
    submit.add_argument("--side", type=Path, default=None, help="the side camera's video")
    submit.add_argument("--iso", type=Path, default=None, help="the iso camera's video")
    submit.add_argument(
        "--recording", type=Path, default=None, help="one MCAP of both cameras instead"
    )
    submit.add_argument(
        "--metadata", type=Path, required=True, help="metadata.json (docs/rig-and-metadata.md)"
    )
    submit.add_argument(
        "--idempotency-key", default=None, help="the same key twice posts the run once"
    )
    submit.add_argument(
        "--wait", action="store_true", help="wait for the job; exit with its status"
    )
    service(submit)

    get = add_command(
        commands,
        "get",
        run_get,
        help="save every result of an experiment",
        description="Save an experiment's every result into DIR: experiment.json, track.json "
        "and .csv, fit.json, reconstruction.json, the meshes, record.mcap, the figures and "
        "provenance.json, each named after the run (17mm-1.5V-LABEL-final.stl).",
    )
    get.add_argument("experiment", help="the experiment's id")
    get.add_argument("--out", type=Path, required=True, help="output folder")
    service(get)
