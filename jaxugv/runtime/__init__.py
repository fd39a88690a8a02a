"""Running a batch of scenarios: memory-bounded chunks of one compiled shape
(``chunks``), sharding over devices (``sharding``), the memory estimate (``memory``), the cache of
exported programs (``exported``), progress reports (``progress``) and the process set-up of the
command-line entry points (``host``)."""
