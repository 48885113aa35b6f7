"""pointmill.workers: per-chunk stages over a :class:`~workers.chunk.PointChunk`.

Stages are pure functions or small classes over numpy arrays. Points come in through
``workers.reader`` (point sources: ``las``, ``copc``), tiles go out through ``workers.writer``;
``workers.lasfile`` reads and rewrites whole files for ``evaluate ground`` and ``classify``.
(``footprints`` and ``morphology`` still write their own export files.)
"""
