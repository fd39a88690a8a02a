"""``python experiments/minmax.py [KEY=VALUE ...]``: where the min-max game pays, regime by regime

The pipeline is :mod:`jaxugv.studies.minmax`; installed, the same command is ``jaxugv-minmax``.
"""

from jaxugv import cli

if __name__ == "__main__":
    cli.minmax()
