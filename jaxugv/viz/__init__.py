"""Figures: numpy in, matplotlib out (``plotting``, ``mc_plots``, ``animation``); no jit,
no config."""
