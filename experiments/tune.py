"""``python experiments/tune.py KEY=VALUE ...``: tune the NMPC weights by gradient (issue 5).

The pipeline is :mod:`jaxugv.studies.tune`; installed, the same command is ``jaxugv-tune``.
"""

from jaxugv import cli

if __name__ == "__main__":
    cli.tune()
