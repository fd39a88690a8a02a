"""Formations: slot shapes in the master frame (``shapes``), communication topologies
(``topology``), neighbour lists of large formations (``neighbors``), pairwise geometry
(``geometry``) and the artificial potential field (``apf``)."""
