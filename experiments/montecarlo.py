"""``python experiments/montecarlo.py [KEY=VALUE ...]``: the study grid over many disturbance seeds.

The pipeline is :mod:`jaxugv.studies.montecarlo`; installed, the same command is
``jaxugv-montecarlo``.
"""

from jaxugv import cli

if __name__ == "__main__":
    cli.montecarlo()
