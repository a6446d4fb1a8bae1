"""The application, between the HTTP edge (``api``) and the science (``pipeline``), by kind.

- ``storage/``: the database and its schema, the blob store, uploads streamed into it, the
  lists' versions, the cache of files made on request;
- ``media/``: the file formats: videos, MCAP recordings, previews, imported tip tracks, the
  command line's files;
- ``jobs/``: the stage catalogue, the cache of stage runs, the lease, the runner, the queue;
- ``cli/``: the command line;
- the modules here: the use cases the routes and the commands call (``experiments``,
  ``calibrations``, ``deletion``, ``figures``, ``health``, ``tokens``; the ``metadata`` they
  validate; ``cancel``, work stopped when its client goes), and what a process is built from
  (``settings``, ``context``, ``errors``, ``version``, ``blas``).
"""
