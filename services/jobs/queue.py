"""The job queue: Huey on SQLite (the embedded default) or Redis (many hosts).

The queue only carries job ids; the job rows are the truth. A worker runs Huey's consumer for
the ``run_job`` task and, beside it, a sweeper that hands the queue again the jobs it may have
lost (``services.jobs.lease.sweep``: a lapsed lease, or queued too long). The sweeper also
removes the blob store's temporary files that a killed upload left behind, and now and then
the stored blobs no upload refers to (a refused upload's videos).
"""

from __future__ import annotations

import logging
import signal
import threading
from typing import TYPE_CHECKING

from huey import Huey, RedisHuey, SqliteHuey

from services.jobs.lease import sweep
from services.storage.db import session_scope

if TYPE_CHECKING:  # built at the edge and handed in
    from services.jobs.run import RunnerContext
    from services.settings import Settings

log = logging.getLogger("helixlab.queue")
TASK = "helixlab.run_job"
# a blob store's temporary file untouched this long was left by an upload whose process died
# (a live upload writes to its file with every megabyte it receives)
TEMPORARY_MAX_AGE_S = 3600.0
#: how often an idle worker looks at a SQLite queue, s
POLL_S = 0.05
#: sweeps between two collections of the blobs no upload refers to (a refused upload's)
BLOB_SWEEP_EVERY = 60


def make_huey(settings: Settings) -> Huey:
    """The queue the settings name; results are not stored (the database has them)."""
    if settings.redis_url:
        return RedisHuey(settings.queue_name, url=settings.redis_url, results=False)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    return SqliteHuey(settings.queue_name, filename=str(settings.queue_file), results=False)


class Queue:
    """Enqueueing job ids, and (in a worker) running them."""

    def __init__(self, huey: Huey, context: RunnerContext | None = None) -> None:
        self.huey = huey
        self.context = context

        def run_job(job_id: str) -> None:
            if self.context is None:
                raise RuntimeError("this process enqueues jobs; it does not run them")
            # the runner where a job runs: the queue itself carries only ids
            from services.jobs.run import execute

            execute(self.context, job_id)

        self._task = huey.task(name=TASK)(run_job)

    def enqueue(self, job_id: str) -> bool:
        """Hand the queue a job id; False when the queue cannot take it now.

        The job's row is committed before and stays queued, so nothing is lost: the sweeper
        hands it over once it has waited ``requeue_s``. A request that made the job is
        answered as usual rather than failed for it.
        """
        try:
            self._task(job_id)
        except Exception:  # Redis restarting, the SQLite queue's disk full: the row has it
            log.warning("job %s not queued now; the sweeper will", job_id, exc_info=True)
            return False
        return True

    def ping(self) -> int:
        """Jobs waiting in the queue; raises when the queue cannot be reached."""
        return len(self.huey)


class Worker:
    """Huey's consumer for ``run_job`` plus the sweeper, in threads of this process."""

    def __init__(
        self,
        queue: Queue,
        requeue_s: float,
        sweep_s: float,
        threads: int,
        blob_grace_s: float | None = None,
    ) -> None:
        self.queue = queue
        self.requeue_s, self.sweep_s = requeue_s, sweep_s
        self.blob_grace_s = blob_grace_s
        # a SQLite queue is polled: Huey's default backoff lets an idle worker sleep up to
        # 10 s before it looks again. A job should start at once: its whole run takes about
        # a second (bench/bench_job.py), and a poll of an empty queue is one indexed SELECT,
        # so an idle worker looks every 50 ms (Redis blocks on the list instead of polling)
        self.consumer = queue.huey.create_consumer(
            workers=threads,
            worker_type="thread",
            periodic=False,
            check_worker_health=True,
            initial_delay=POLL_S,
            backoff=1.0,
            max_delay=POLL_S,
        )
        self._stop = threading.Event()
        self._sweeper = threading.Thread(target=self._sweep, name="sweeper", daemon=True)

    def _collect_blobs(self) -> None:
        from services.deletion import collect_blobs  # the science's imports, not the CLI's

        context = self.queue.context
        with session_scope(context.sessions) as session:
            collect_blobs(session, context.blobs, self.blob_grace_s)

    def _sweep(self) -> None:
        sweeps = 0
        while not self._stop.wait(self.sweep_s):
            sweeps += 1
            if self.blob_grace_s is not None and sweeps % BLOB_SWEEP_EVERY == 0:
                try:
                    self._collect_blobs()
                except Exception:  # the database or the store is away: the next one retries
                    log.exception("collecting unreferenced blobs failed")
            try:
                context = self.queue.context
                sweep(context.sessions, context.lease, self.queue.enqueue, self.requeue_s)
            except Exception:  # the database or the queue is away: the next sweep retries
                log.exception("sweep failed")
            try:
                self.queue.context.blobs.sweep_temporary(TEMPORARY_MAX_AGE_S)
            except OSError:
                log.exception("sweeping the blob store's temporary files failed")

    def start(self) -> None:
        """Start in the background of a process that handles its own signals (the API's)."""
        self._sweeper.start()
        # Huey's consumer takes SIGTERM and SIGINT for itself, which would leave the server
        # around it deaf to them; it runs here as a guest, so the host's handlers come back
        signals = [signal.SIGTERM, signal.SIGINT, signal.SIGHUP]
        saved = {number: signal.getsignal(number) for number in signals}
        self.consumer.start()
        for number, handler in saved.items():
            signal.signal(number, handler)

    def run(self) -> None:
        """Run until interrupted (``helixlab worker``)."""
        self._sweeper.start()
        self.consumer.run()

    def stop(self) -> None:
        self._stop.set()
        self.consumer.stop(graceful=False)
