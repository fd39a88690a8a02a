"""The closed loop: the receding-horizon rollout (``rollout``), metrics folded over samples
(``metrics``, ``online``) and the plant disturbance models (``disturbance``)."""
