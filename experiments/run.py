"""``python experiments/run.py KEY=VALUE ...``: one study from config (SPEC §9).

The pipeline is :mod:`jaxugv.studies.run`; installed, the same command is ``jaxugv-run``.
"""

from jaxugv import cli

if __name__ == "__main__":
    cli.run()
