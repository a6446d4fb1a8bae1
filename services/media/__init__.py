"""The files the service reads and writes, by format: videos (``video``), MCAP recordings of
both cameras (``recording``), a video's first frame as PNG (``previews``), tip tracks a lab
already has (``tracks``), and the command line's input files and output folders (``files``)."""
