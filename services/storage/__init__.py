"""Where the service keeps things: the database (engine, sessions, migrations; ``db``) and its
schema (``models``), the content-addressed blob store (``blobs``) and the uploads streamed into
it (``uploads``), the versions that let a list's answer be kept (``lists``), and the bounded
cache of files made on request (``variants``)."""
