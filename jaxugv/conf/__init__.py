"""The packaged hydra configs (read by hydra as ``pkg://jaxugv.conf``; ``conf/`` of a checkout
links here). One yaml file per entry point, ``model/`` one per built-in vehicle."""
