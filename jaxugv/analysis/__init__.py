"""What a study asks of the closed loop: gradients through it (``gradients``), the
worst-case disturbance search (``worstcase``) and Monte-Carlo statistics (``montecarlo``)."""
