"""The service's commands: serve, worker, token create, migrate, demo (the README's table)."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from services.cli.parser import add_command, finite_float, positive_int, subcommands
from services.media.files import InputError
from services.settings import Settings
from services.storage.db import migrate, session_scope
from services.tokens import create_token, has_tokens


def _settings(args: argparse.Namespace, **given: Any) -> Settings:
    """The settings from the environment, with what the command line gives on top (the data
    folder of ``--data-dir``, and ``given``)."""
    if getattr(args, "data_dir", None) is not None:
        given["data_dir"] = args.data_dir
    try:
        return Settings(**given)
    except Exception as e:
        raise InputError(f"bad setting: {' '.join(str(e).split())}") from None


def run_migrate(args: argparse.Namespace) -> None:
    settings = _settings(args)
    migrate(settings.resolved_database_url, settings.resolved_blob_dir)
    print("database schema is up to date")


def run_token(args: argparse.Namespace) -> None:
    from services.context import build

    settings = _settings(args)
    migrate(settings.resolved_database_url, settings.resolved_blob_dir)
    services = build(settings)
    with session_scope(services.sessions) as session:
        secret = create_token(session, args.scope, args.name or "")
    print(secret)


def run_serve(args: argparse.Namespace) -> None:
    import uvicorn

    from api.main import create
    from services.context import build

    settings = _settings(args, embedded_worker=not args.no_worker)
    migrate(settings.resolved_database_url, settings.resolved_blob_dir)
    services = build(settings)
    with session_scope(services.sessions) as session:
        first = not has_tokens(session)
        secret = create_token(session, "write", "first write token") if first else None
    services.engine.dispose()
    url = f"http://{args.host}:{args.port}"
    print(f"helixlab serving {url} (API {url}/api/v1, docs {url}/docs)", flush=True)
    if secret:
        print(f"write token: {secret}", flush=True)
    else:
        # always a second line: whoever reads two lines for a token must not wait forever
        print("tokens: made already; helixlab token create makes another", flush=True)
    uvicorn.run(create(settings), host=args.host, port=args.port, log_level="warning")


def run_worker(args: argparse.Namespace) -> None:
    from services.context import build
    from services.jobs.queue import Worker
    from services.media.video import quiet_decoders

    settings = _settings(args)
    quiet_decoders()
    migrate(settings.resolved_database_url, settings.resolved_blob_dir)
    services = build(settings)
    print(f"helixlab worker {services.runner.lease.worker_id} taking jobs", flush=True)
    Worker(
        services.queue,
        settings.requeue_s,
        settings.sweep_s,
        settings.worker_threads,
        blob_grace_s=settings.blob_grace_s,
    ).run()


DEMO_RUNS = ((8.5, 1.0), (8.5, 1.5), (10.5, 1.0), (10.5, 1.5), (17.0, 1.0), (17.0, 1.5))


def run_demo(args: argparse.Namespace) -> None:
    """Render the paper's three diameters at two voltages and submit them."""
    import httpx

    from services.cli import synth

    if not args.token:
        raise InputError("a write token is needed: --token T (helixlab serve prints one)")
    headers = {"Authorization": f"Bearer {args.token}"}
    jobs: list[dict[str, Any]] = []
    with (
        tempfile.TemporaryDirectory() as scratch,
        httpx.Client(base_url=args.url, headers=headers, timeout=120) as client,
    ):
        for diameter, voltage in DEMO_RUNS:
            folder = Path(scratch) / f"{diameter:g}mm-{voltage:g}V"
            synth.run(
                synth.parse(
                    [
                        "--outer-diameter-mm",
                        str(diameter),
                        "--voltage-v",
                        str(voltage),
                        "--out",
                        str(folder),
                        "--duration-s",
                        str(args.duration_s),
                        "--noise",
                        "2",
                    ]
                )
            )
            with (folder / "side.mp4").open("rb") as side, (folder / "iso.mp4").open("rb") as iso:
                response = client.post(
                    "/api/v1/experiments",
                    files={
                        "side": ("side.mp4", side, "video/mp4"),
                        "iso": ("iso.mp4", iso, "video/mp4"),
                        "metadata": (None, (folder / "metadata.json").read_text()),
                    },
                    headers={"Idempotency-Key": f"demo-{diameter:g}-{voltage:g}"},
                )
            if response.status_code not in (200, 202):  # 200: the run is there already
                raise InputError(
                    f"{args.url} refused the demo run: {response.status_code} {response.text}"
                )
            jobs.append({"outer_diameter_mm": diameter, "voltage_v": voltage, **response.json()})
            print(f"submitted {diameter:g} mm at {voltage:g} V: {response.json()['job_id']}")
        if args.wait:
            deadline = time.monotonic() + args.wait
            pending = {j["job_id"] for j in jobs}
            while pending and time.monotonic() < deadline:
                for job_id in sorted(pending):
                    status = client.get(f"/api/v1/jobs/{job_id}").json()["status"]
                    if status in ("succeeded", "failed"):
                        pending.discard(job_id)
                        print(f"job {job_id}: {status}")
                time.sleep(1.0)
            if pending:
                raise InputError(f"{len(pending)} demo job(s) not finished in {args.wait:g} s")
    json.dump(jobs, sys.stdout, indent=1)
    print()


def add_parsers(commands: Any) -> None:
    def data_dir(parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "--data-dir",
            type=Path,
            default=None,
            help="HELIXLAB_DATA_DIR: the SQLite file, the queue and the blobs",
        )

    serve = add_command(commands, "serve", run_serve, help="the service: API and a worker")
    serve.add_argument("--host", default="127.0.0.1", help="the address to listen on")
    serve.add_argument("--port", type=positive_int, default=8000, help="the port to listen on")
    serve.add_argument("--no-worker", action="store_true", help="the API alone (scale-out)")
    data_dir(serve)

    worker = add_command(commands, "worker", run_worker, help="a worker alone, for scale-out")
    data_dir(worker)

    token = add_command(commands, "token", None, help="API tokens")
    create = add_command(
        subcommands(token, "token_command"), "create", run_token, help="print a new token"
    )
    create.add_argument(
        "--scope", choices=("read", "write"), required=True, help="write also posts runs"
    )
    create.add_argument("--name", default=None, help="a note on whose token it is")
    data_dir(create)

    migration = add_command(
        commands, "migrate", run_migrate, help="bring the database schema up to date"
    )
    data_dir(migration)

    demo = add_command(
        commands, "demo", run_demo, help="submit the paper's diameters at two voltages"
    )
    demo.add_argument("--url", default="http://127.0.0.1:8000", help="the service's URL")
    demo.add_argument("--token", default=None, help="a write token")
    demo.add_argument(
        "--duration-s", type=finite_float, default=6.0, help="length of each demo video"
    )
    demo.add_argument(
        "--wait",
        type=finite_float,
        default=0.0,
        help="seconds to wait for the jobs to finish (0: do not wait)",
    )
