"""The closed loop: its data (``problem``: ``Problem``, ``ScenarioParams``, ``Trajectory``), the
stages of one sample (``stages``), the fold over samples (``rollout``), metrics folded over
samples (``metrics``, ``online``) and the plant disturbance models (``disturbance``)."""
