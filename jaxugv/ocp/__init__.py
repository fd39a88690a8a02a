"""The optimal control problem over one horizon: quadratic costs (``costs``), the PMP
Hamiltonian and single shooting on the initial costate (``pmp``), multiple shooting
(``multishoot``), the disturbance player of the min-max game (``robust``), and the numerics they
share (``linalg``, ``fastmath``, ``lanes``)."""
