# @package _global_
# The planar second-order unicycle (SPEC §10): state (x, y, theta, v), control (a, omega).
# Defaults (Q, R, P, initial column behind the master, master reference (10, 5, 0, 0)) live
# with the model (jaxugv/models/unicycle.py: UNICYCLE); keys left null in config.yaml take them.
model: unicycle
# A model of your own: a plugin, an entry point of the group jaxugv.models that your package
# declares (README: adding a vehicle); model=<name> then selects it without a yaml file here.
