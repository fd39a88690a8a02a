"""``python experiments/horizon.py``: the horizon study (issue 10 item 4; SPEC §8, §10, §11).

The pipeline is :mod:`jaxugv.studies.horizon`; installed, the same command is ``jaxugv-horizon``.
"""

from jaxugv import cli

if __name__ == "__main__":
    cli.horizon()
