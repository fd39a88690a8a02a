"""Results as data: the sweepable axes (``axes``), the results store of a run directory
(``store``) and the tidy ``metrics.csv`` tables (``tables``)."""
