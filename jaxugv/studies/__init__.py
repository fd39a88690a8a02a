"""The study pipelines behind the command-line entry points: config validation
(``config``, ``overrides``, ``tune_config``), config -> pytrees (``build``), failure diagnoses
(``diagnose``), and one module per study (``run``, ``thesis`` with its ``report``, ``horizon``,
``montecarlo``, ``worstcase``, ``tune`` and ``robust_tuning`` with their shared ``tuning_loop``)."""
