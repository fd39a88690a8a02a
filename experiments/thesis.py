"""``python experiments/thesis.py``: the main job, every study of thesis chapter 3 (SPEC §9).

The pipeline is :mod:`jaxugv.studies.thesis`; installed, the same command is ``jaxugv-thesis``.
"""

from jaxugv import cli

if __name__ == "__main__":
    cli.thesis()
