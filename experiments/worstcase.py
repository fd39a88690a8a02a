"""``python experiments/worstcase.py [KEY=VALUE ...]``: the worst bounded disturbance of every study

The pipeline is :mod:`jaxugv.studies.worstcase`; installed, the same command is
``jaxugv-worstcase``.
"""

from jaxugv import cli

if __name__ == "__main__":
    cli.worstcase()
