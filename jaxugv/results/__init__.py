"""Results as data: the sweepable axes (``axes``) and the results store of a run directory
(``store``: chunk files, manifest, labeled :class:`~jaxugv.results.store.StudyResults`, reload,
merge, the tidy ``metrics.csv`` tables)."""
