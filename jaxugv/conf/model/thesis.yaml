# @package _global_
# The thesis UGV (SPEC §1): state (x, v, theta), control (F, omega), position (x, x tan theta).
# Its default weights, initial states and master reference live with the model
# (jaxugv/models/dynamics.py: THESIS); keys left null in config.yaml take them.
model: thesis
