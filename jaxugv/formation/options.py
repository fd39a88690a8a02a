"""The options of the formation and of the agents' interaction: the formation's shape (config
group ``formation``), the APF, its topology and the neighbour search (``apf`` and the
``topology*`` / ``safety_radius`` keys; SPEC §5-§6)."""

from __future__ import annotations

from dataclasses import dataclass

from jaxugv.formation.apf import PLACEMENTS
from jaxugv.formation.shapes import SHAPES
from jaxugv.formation.topology import TOPOLOGIES
from jaxugv.options import Options, option


@dataclass(frozen=True)
class FormationOptions(Options):
    """The followers' slots around the master (:mod:`jaxugv.formation.shapes`); their scale is
    the ``formation_radius`` axis."""

    GROUP = "formation"
    shape: str = "polygon"  # jaxugv.formation.shapes.SHAPES (polygon: the thesis pentagon)

    def __post_init__(self):
        self._choice("shape", SHAPES)


START = ("model", "slots", "grid")  # where the agents start (StartOptions.start)


@dataclass(frozen=True)
class StartOptions(Options):
    """Where the agents start (:func:`jaxugv.formation.shapes.start_states`): ``model``, the
    model's ``initial_states`` (the thesis line, 0.1 m apart: the default); ``slots``, the
    master there and every follower on its formation slot around it (no formation error at
    ``t_0``); ``grid``, the followers on a square grid of ``spacing`` behind the master. Data
    of the scenario (``s0``), not of the compiled problem."""

    GROUP = "start"
    start: str = option("model", key="start")
    spacing: float = option(1.0, key="start_spacing")  # grid: metres between neighbours

    def __post_init__(self):
        self._choice("start", START)
        self._number("spacing", positive=True)


@dataclass(frozen=True)
class ApfOptions(Options):
    """Where the artificial potential field enters, which pairs it links and how they are
    found; its radius and intensity are axes (dynamic values).

    ``placement = None`` is the APF off, the default of a :class:`jaxugv.Problem`; a study sets
    it from ``apf.placement`` when some point has an ``apf.intensity``.
    ``max_neighbors = None`` forms all ``N^2`` pairs (the thesis' way); an integer ``k`` lets
    each agent feel its ``k`` nearest linked agents, found by a cell search
    (:mod:`jaxugv.formation.neighbors`) whose cells are at least ``min_search_radius`` wide (the
    metrics' near-collision distance ``safety_radius``)."""

    GROUP = "apf"
    placement: str | None = None  # None (off) | "prediction" | "plant" | "cost"
    topology: str = option("star", key="topology")  # "star" (eq. 3.1) | "radius" (time-varying)
    max_neighbors: int | None = option(None, key="topology_max_neighbors")
    cell_capacity: int = option(16, key="topology_cell_capacity")  # agents per cell
    min_search_radius: float = option(0.5, key="safety_radius")

    def __post_init__(self):
        self._choice("placement", (None, *PLACEMENTS))
        self._choice("topology", TOPOLOGIES)
        self._integer("max_neighbors", minimum=1, optional=True)
        self._integer("cell_capacity", minimum=1)
        self._number("min_search_radius", positive=True)
