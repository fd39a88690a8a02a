"""``python experiments/falsify.py [KEY=VALUE ...]``: requirements falsified, ARCH-COMP protocol

The pipeline is :mod:`jaxugv.studies.falsify`; installed, the same command is
``jaxugv-falsify``.
"""

from jaxugv import cli

if __name__ == "__main__":
    cli.falsify()
