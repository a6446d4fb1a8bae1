"""The job machinery, one module per concept.

``catalogue``
    the stages of a run, in order: each one's params (``pipeline.stages``) and run function
``cache``
    a stage run's outputs found by its cache key; artifacts' bytes in the blob store
``lease``
    claiming a job, its heartbeat, the sweep of lapsed leases and the one retry-or-fail policy
``run``
    the runner: a claimed job's stages, each recorded as it goes; deferred outputs on request
``queue``
    Huey: enqueueing job ids, and a worker's consumer and sweeper
"""
