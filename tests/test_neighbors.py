"""Neighbour-limited geometry (jaxugv.formation.neighbors, issue 12): the cell list finds exactly
the agents
within its radius (brute force in numpy is the reference), counts a full cell instead of hiding
it, the topologies on candidate lists are the dense graphs, the k-nearest APF force is the sum
over the k nearest linked agents, and with k >= N - 1 the closed loop is the dense one."""

import jax.numpy as jnp
import numpy as np
import pytest
from scenarios import scenario
from tests_support import EXACT

import jaxugv
from jaxugv.formation import neighbors as nb
from jaxugv.formation.apf import ApfParams, neighbor_forces, repulsive_forces
from jaxugv.formation.options import ApfOptions
from jaxugv.formation.topology import radius_adjacency, radius_links, star_adjacency, star_links
from jaxugv.models.dynamics import THESIS
from jaxugv.options import ConfigError
from jaxugv.runtime import memory
from jaxugv.sim.problem import ScenarioParams
from jaxugv.sim.rollout import simulate
from jaxugv.sim.stages import geometry


def _cloud(n: int, spread: float, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-spread, spread, (n, 2))


def _found(c: nb.Candidates, i: int) -> set[int]:
    return set(np.asarray(c.index[i])[np.asarray(c.valid[i])].tolist())


@pytest.mark.parametrize("h", [0.7, 2.5])
def test_candidates_are_every_agent_within_the_radius(h):
    p = _cloud(300, 10.0)
    c = nb.cell_candidates(jnp.asarray(p), jnp.asarray(h), capacity=40)
    assert not bool(jnp.any(c.overflow))
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    for i in range(len(p)):
        within = set(np.flatnonzero((d[i] < h) & (np.arange(len(p)) != i)).tolist())
        found = _found(c, i)
        assert within <= found, i  # all agents closer than h, possibly more (the 3 x 3 block)
        assert all(d[i, j] < 2 * np.sqrt(2) * h for j in found)
        assert len(found) == len(np.asarray(c.index[i])[np.asarray(c.valid[i])])  # no repeats
    nearest = np.where(np.eye(len(p), dtype=bool), np.inf, d).min(1)
    close = nearest < h  # exact there; farther, some candidate or inf (none in the block)
    assert close.sum() > 100 and (h > 1 or (~close).sum() > 10)
    found = np.asarray(nb.nearest_distance(c, h))
    np.testing.assert_allclose(found[close], nearest[close], rtol=1e-14)
    assert np.all(np.isinf(found[~close]))


def test_a_full_cell_is_counted_not_hidden():
    p = np.concatenate([np.full((5, 2), 0.25) + 1e-3 * np.arange(5)[:, None], [[40.0, 40.0]]])
    c = nb.cell_candidates(jnp.asarray(p), jnp.asarray(1.0), capacity=3)
    assert np.asarray(c.overflow).tolist() == [True] * 5 + [False]
    assert bool(jnp.all(jnp.isinf(nb.nearest_distance(c, 1.0)[-1])))  # alone within the radius


def test_topologies_on_candidate_lists_are_the_dense_graphs():
    # two clusters and two isolated agents (repaired to their nearest neighbour)
    p = np.concatenate([_cloud(20, 2.0, 1), _cloud(20, 2.0, 2) + 30.0, [[12.0, 0.0], [0.0, 14.0]]])
    n = len(p)
    c = nb.cell_candidates(jnp.asarray(p), jnp.asarray(100.0), capacity=n)  # all candidates
    dense = np.asarray(radius_adjacency(jnp.asarray(p), 5.0)) > 0
    sparse = np.asarray(radius_links(c.index, c.dist, c.valid, 5.0))
    star = np.asarray(star_links(c.index) & c.valid)
    for i in range(n):
        cand = np.asarray(c.index[i])
        assert set(cand[sparse[i]].tolist()) == set(np.flatnonzero(dense[i]).tolist()), i
        assert set(cand[star[i]].tolist()) == set(np.flatnonzero(star_adjacency(n)[i]).tolist())
    assert dense[40].sum() == 1 and dense[41].sum() == 1  # the repairs were exercised


def test_a_repair_between_equidistant_neighbours_picks_the_lowest_index_as_dense():
    # agent 0 is isolated for R = 0.5, its two nearest (1 and 2) are 1 away, each paired; 2
    # sits in agent 0's cell, 1 in the next one: first in candidate order is 2, not 1
    p = np.array([[0.0, 0.0], [0.0, 1.0], [0.0, -1.0], [0.0, 1.3], [0.0, -1.3], [5.0, 5.0]])
    c = nb.cell_candidates(jnp.asarray(p), jnp.asarray(1.5), capacity=6)
    first = int(c.index[0][np.flatnonzero(np.asarray(c.valid[0]) & np.isclose(c.dist[0], 1))[0]])
    assert first == 2  # the case a plain argmin over the candidates gets wrong
    dense = np.asarray(radius_adjacency(jnp.asarray(p), 0.5)) > 0
    sparse = np.asarray(radius_links(c.index, c.dist, c.valid, 0.5))
    assert set(np.asarray(c.index[0])[sparse[0]].tolist()) == set(np.flatnonzero(dense[0])) == {1}


def test_k_nearest_force_is_the_sum_over_the_k_nearest_linked_agents():
    p = _cloud(60, 3.0, 3)
    k, r, m = 3, 2.0, 7.0
    params = scenario(60)._replace(apf_radius=jnp.asarray(r), apf_intensity=jnp.asarray(m))
    problem = jaxugv.Problem(
        n_agents=60, n_steps=1, apf={"placement": "prediction", "topology": "star"}
    )
    geo = geometry(problem.replace(apf={"max_neighbors": k}), params, jnp.asarray(p))
    force = np.asarray(neighbor_forces(geo.diff, geo.dist, geo.links, ApfParams(r, m)))
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    expected = np.zeros_like(p)
    for i in range(60):
        linked = [0] if i else list(range(1, 60))  # star: followers see the master
        near = sorted((j for j in linked if d[i, j] < r), key=lambda j: d[i, j])[:k]
        for j in near:
            expected[i] += m * np.exp(-d[i, j]) * (p[i] - p[j]) / d[i, j]
    assert np.abs(expected[0]).max() > 0 and np.abs(expected[1:]).max() > 0
    np.testing.assert_allclose(force, expected, rtol=1e-12, atol=1e-12)
    dense = repulsive_forces(jnp.asarray(p), jnp.asarray(star_adjacency(60)), ApfParams(r, m))
    assert not np.allclose(force[0], dense[0])  # the master feels more than 3 followers densely


@pytest.mark.parametrize("link_radius", [1.5, 10.0])  # repairs that act (R < r); R > h
def test_forces_of_the_neighbour_lists_are_those_of_the_full_graph(link_radius):
    # clusters, stragglers 2.6 from them (isolated for R = 1.5, within r = 3), lone agents
    p = np.concatenate(
        [_cloud(30, 1.5, 4), _cloud(30, 1.5, 5) + 9.0, [[4.1, 0.0], [0.0, 4.1], [30.0, 30.0]]]
    )
    n, r, m = len(p), 3.0, 5.0
    params = scenario(n)._replace(
        apf_radius=jnp.asarray(r),
        apf_intensity=jnp.asarray(m),
        topology_radius=jnp.asarray(link_radius),
    )
    problem = jaxugv.Problem(
        n_agents=n, n_steps=1, apf={"placement": "prediction", "topology": "radius"}
    )
    geo = geometry(
        problem.replace(apf={"max_neighbors": n - 1, "cell_capacity": n}), params, jnp.asarray(p)
    )
    sparse = neighbor_forces(geo.diff, geo.dist, geo.links, ApfParams(r, m))
    links = radius_adjacency(jnp.asarray(p), link_radius)
    dense = repulsive_forces(jnp.asarray(p), links, ApfParams(r, m))
    np.testing.assert_allclose(sparse, dense, rtol=1e-12, atol=1e-12)
    if link_radius < r:  # the stragglers feel the clusters through their repair links only
        assert float(jnp.min(jnp.abs(dense[60:62]).sum(-1))) > 1e-3


def _spread_formation() -> ScenarioParams:
    # agent 3 stands off on its own (none within R = 2): repaired to agent 5, 2.7 away < r
    s0 = jnp.array([[5.0, 0, 0], [5.1, 0, 0], [5.2, 0, 0], [8.2, 0, 0], [5.4, 0, 0], [5.5, 0, 0]])
    return scenario(6)._replace(
        s0=s0,
        apf_radius=jnp.asarray(3.5),
        apf_intensity=jnp.asarray(17.5),
        topology_radius=jnp.asarray(2.0),
    )


@pytest.mark.slow
@pytest.mark.parametrize("topology, placement", [("radius", "cost"), ("star", "prediction")])
def test_closed_loop_with_k_at_least_n_minus_1_is_the_dense_one(topology, placement):
    params = _spread_formation()
    apf = {"placement": placement, "topology": topology}
    dense = jaxugv.Problem(n_agents=6, n_steps=30, apf=apf, solver=EXACT)
    a = simulate(dense, params)
    b = simulate(dense.replace(apf={"max_neighbors": 5, "cell_capacity": 6}), params)
    assert float(jnp.max(jnp.abs(a.apf_force))) > 1.0  # the APF acts
    if topology == "radius":
        assert float(jnp.abs(a.apf_force[0, 3, 0])) > 0.1  # through the repair link
    for field in ("s", "u", "lam", "apf_force"):
        np.testing.assert_allclose(getattr(b, field), getattr(a, field), rtol=1e-10, atol=1e-10)
    ma, mb = jaxugv.summarise(a, params, model=THESIS), jaxugv.summarise(b, params, model=THESIS)
    for name in ("min_distance", "close_samples", "consumption", "err_x"):
        np.testing.assert_allclose(mb[name], ma[name], rtol=1e-10, atol=1e-10)
    assert int(jnp.sum(mb["neighbor_overflow"])) == 0 and a.nearest is None


def test_memory_of_10000_agents_with_neighbour_lists_is_below_4_gib():
    dense = jaxugv.Problem(n_agents=10_000, n_steps=100, apf={"placement": "prediction"})
    limited = dense.replace(apf={"max_neighbors": 8, "topology": "radius"})
    assert memory.chunk_bytes(dense, 1) > 4 * 2**30 / 3  # 1.7 GB of pairs a lane, 2 lanes pad
    assert memory.chunk_bytes(limited, 2) < 2**30 / 4
    with pytest.raises(MemoryError, match="topology_max_neighbors"):
        memory.check(dense, chunk=2, available=2**31)
    memory.check(limited, chunk=2, available=2**31)


def test_config_keys_reach_the_problem():
    from tests_support import base_config

    from jaxugv.studies.build import make_problem
    from jaxugv.studies.config import validate

    cfg = base_config(topology_max_neighbors=8, topology_cell_capacity=24, safety_radius=0.7)
    problem = make_problem(validate(cfg))
    assert (
        problem.apf.max_neighbors,
        problem.apf.cell_capacity,
        problem.apf.min_search_radius,
    ) == (8, 24, 0.7)
    assert make_problem(validate(base_config())).apf.max_neighbors is None  # all pairs by default


def test_a_search_that_would_miss_near_collisions_is_refused():
    problem = jaxugv.Problem(
        n_agents=2, n_steps=1, apf={"max_neighbors": 1, "min_search_radius": 0.5}
    )
    with pytest.raises(ValueError, match="safety_radius = 2.0"):
        jaxugv.simulate_metrics(
            problem, scenario(2), options=jaxugv.MetricOptions(safety_radius=2.0)
        )


@pytest.mark.parametrize(
    "field, value", [("max_neighbors", 0), ("cell_capacity", 2.5), ("min_search_radius", 0.0)]
)
def test_bad_neighbour_options_are_named(field, value):
    key = ApfOptions.key(field)  # the config key, e.g. topology_max_neighbors
    with pytest.raises(ConfigError, match=f"config key '{key}' = {value!r}"):
        jaxugv.Problem(n_agents=2, n_steps=1, apf={field: value})
