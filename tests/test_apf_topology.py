"""APF forces and potential, topologies, disturbance draws (unit level); the critical gamma:
test_critical_gamma.py."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scenarios import scenario, simulate

import jaxugv
from jaxugv.formation.apf import ApfParams, repulsive_forces, repulsive_potential
from jaxugv.formation.topology import radius_adjacency, star_adjacency
from jaxugv.models.dynamics import THESIS

APF = ApfParams(radius=jnp.array(2.0), intensity=jnp.array(10.0))


def test_apf_force_vanishes_beyond_radius_and_points_away():
    links = jnp.ones((2, 2)) - jnp.eye(2)
    for d in (0.3, 1.0, 1.99):
        p = jnp.array([[1.0, 2.0], [1.0 + d * 0.6, 2.0 + d * 0.8]])
        f = np.asarray(repulsive_forces(p, links, APF))
        away = np.asarray(p[0] - p[1]) / d
        # magnitude m exp(-d), direction (p_i - p_j)/d, equal and opposite on the pair
        np.testing.assert_allclose(f[0], 10.0 * np.exp(-d) * away, rtol=1e-12)
        np.testing.assert_allclose(f[1], -f[0], rtol=1e-12)
    for d in (2.0, 2.5, 10.0):
        p = jnp.array([[0.0, 0.0], [d, 0.0]])
        assert np.all(np.asarray(repulsive_forces(p, links, APF)) == 0.0)
    # unlinked agents do not repel, however close
    p = jnp.array([[0.0, 0.0], [0.1, 0.0]])
    assert np.all(np.asarray(repulsive_forces(p, jnp.zeros((2, 2)), APF)) == 0.0)


def test_apf_force_is_minus_gradient_of_potential():
    p_i, nb = jnp.array([0.4, -0.2]), jnp.array([[1.0, 0.3], [5.0, 5.0]])
    grad = jax.grad(repulsive_potential)(p_i, nb, jnp.array([1.0, 1.0]), APF)
    p = jnp.concatenate([p_i[None], nb])
    links = jnp.zeros((3, 3)).at[0, 1:].set(1.0)
    np.testing.assert_allclose(
        -np.asarray(grad), np.asarray(repulsive_forces(p, links, APF))[0], rtol=1e-12, atol=1e-15
    )


def test_star_adjacency_is_thesis_eq_3_1():
    a = star_adjacency(6)
    assert a[0, 1:].tolist() == [1.0] * 5 and a[1:, 0].tolist() == [1.0] * 5
    assert a[1:, 1:].sum() == 0 and np.all(np.diag(a) == 0)


def test_radius_graph_and_isolated_node_repair():
    # 0-1 close (linked); 2 isolated, nearest is 1; 3 and 4 far from all but 3-4 close.
    p = jnp.array([[0.0, 0.0], [5.0, 0.0], [20.0, 0.0], [100.0, 0.0], [108.0, 0.0]])
    a = np.asarray(radius_adjacency(p, 10.0))
    expected = np.zeros((5, 5))
    for i, j in [(0, 1), (3, 4), (1, 2)]:  # (1, 2): repair of isolated 2 to its nearest
        expected[i, j] = expected[j, i] = 1.0
    np.testing.assert_array_equal(a, expected)
    # two isolated agents (the thesis code would repair only one): both get linked
    p = jnp.array([[0.0, 0.0], [1.0, 0.0], [50.0, 0.0], [-40.0, 0.0]])
    a = np.asarray(radius_adjacency(p, 10.0))
    assert a[2, 1] == a[1, 2] == 1.0 and a[3, 0] == a[0, 3] == 1.0
    assert np.all(a.sum(axis=1) >= 1) and np.all(a == a.T) and np.all(np.diag(a) == 0)
    # inside jit with a traced radius
    jitted = jax.jit(radius_adjacency)(p, jnp.array(100.0))
    assert float(jnp.sum(jitted)) == 4 * 3


def test_thesis_disturbance_seed_42():
    # SPEC §4: MATLAB rng(42) with w = 0.2 (-1 + 2 rand)
    np.testing.assert_allclose(
        jaxugv.thesis_disturbance(42), [-0.050183952461055, 0.180285722563966], rtol=0, atol=1e-14
    )
    assert not np.allclose(jaxugv.thesis_disturbance(43), jaxugv.thesis_disturbance(42))


def _approach(placement: str, m: float):
    """Two agents; agent 1 targets the spot agent 0 sits on, from 1.5 away along x."""
    problem = jaxugv.Problem(
        n_agents=2, n_steps=800, apf={"placement": placement, "topology": "radius"}
    )
    params = scenario(2, master_ref=(8.0, 0.0, 0.0))
    params = params._replace(
        s0=jnp.array([[8.0, 0.0, 0.0], [6.5, 0.0, 0.0]]),
        formation_radius=jnp.array(1e-3),  # follower slot ~ on top of the master
        apf_radius=jnp.array(2.0),
        apf_intensity=jnp.array(m),
    )
    traj = simulate(problem, params)
    return jaxugv.summarise(traj, params, model=THESIS)


@pytest.mark.parametrize("placement", ["cost"])
def test_larger_intensity_keeps_agents_further_apart(placement):
    d = [float(_approach(placement, m)["min_distance"][1]) for m in (0.0, 20.0, 200.0)]
    assert d[0] < 0.05  # without APF the follower drives onto the master
    assert d[0] < d[1] < d[2], d


def test_prediction_placement_pushes_the_bvp_model_with_the_force_at_t_k():
    # thesis 3.3: the x component of the APF force at t_k enters the x equation of the model
    # inside the BVP; check the first solve of the closed loop against a hand-made solve.
    from jaxugv.formation.shapes import formation_references
    from jaxugv.models.dynamics import planar_position
    from jaxugv.sim.problem import controller_params

    problem = jaxugv.Problem(
        n_agents=2, n_steps=1, apf={"placement": "prediction"}, solver={"method": "newton"}
    )
    params = scenario(2)._replace(
        s0=jnp.array([[8.0, 0.0, 0.0], [7.2, 0.0, 0.1]]),
        apf_radius=jnp.array(2.0),
        apf_intensity=jnp.array(10.0),
    )
    traj = simulate(problem, params)
    p = planar_position(params.s0)
    d = np.asarray(p[1] - p[0])
    dist = np.linalg.norm(d)
    force_on_1 = 10.0 * np.exp(-dist) * d / dist  # by hand: m exp(-d) (p_i - p_j) / d
    np.testing.assert_allclose(np.asarray(traj.apf_force[0, 1]), force_on_1, rtol=1e-12)
    ref = formation_references(params.s0, params.master_ref, params.formation_radius, model=THESIS)
    cp = jax.tree.map(lambda a: a[1], controller_params(params))
    push = jnp.array([force_on_1[0], 0.0, 0.0])
    kw = dict(model=THESIS, **problem.solver.shooting_kwargs)  # the closed loop's stopping rule
    sol = jaxugv.solve_shooting(params.s0[1], ref[1], jnp.zeros(3), push, cp, **kw)
    np.testing.assert_allclose(np.asarray(traj.u[0, 1]), np.asarray(sol.u0), rtol=1e-10)
    bare = jaxugv.solve_shooting(params.s0[1], ref[1], jnp.zeros(3), jnp.zeros(3), cp, **kw)
    assert np.max(np.abs(np.asarray(sol.u0 - bare.u0))) > 1e-3  # the push changes the control


def test_plant_placement_pushes_the_vehicle():
    d = [float(_approach("plant", m)["min_distance"][1]) for m in (0.0, 20.0)]
    assert d[0] < 0.05 and d[1] > 1.0, d  # the repelled follower never closes in
