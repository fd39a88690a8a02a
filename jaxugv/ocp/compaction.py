"""A batched loop that runs only on the lanes that need it, gathered into a few slots.

``vmap`` of a ``while_loop`` runs its body on every lane until the slowest one stops: a batch of
solves costs as many iterations of all its lanes as its hardest solve takes. Where hard solves
are rare that multiplies the cost. In the thesis grid (72 lanes of 6 agents, so 216 solves a
device on 2 devices), the exact-Newton phase after Broyden ran in 155 and 195 of the devices'
4001 samples. In most of those samples only 1 to 12 of the 216 solves needed it: a lane near
a saturation kink, or a game about to diverge. Each time, all 216 solves took its up to 10
Newton steps.

:func:`compacted` wraps a per-lane ``fun(state, *inputs) -> state`` that returns its state
unchanged where ``needs(state, *inputs)`` is False (a ``while_loop`` whose condition fails at
once). Called on one lane it is ``fun``. Under ``vmap`` (any nesting, e.g. agents, then lanes;
the levels are merged into one batch of ``B`` lanes, as :mod:`jaxugv.ocp.lanes` does) it runs
rounds while some lane needs ``fun``. A round gathers up to :func:`slot_count` ``(B)`` of those
lanes into slots, runs ``vmap(fun)`` on the slots alone, and scatters their states back. A
slot left over repeats a lane that needs nothing, which stops at once; its result is dropped.
A batch with no lane in need costs one test; one where every lane needs ``fun`` (the first
sample's Newton seed) takes ``B / slots`` rounds of the same total width.

Batches below :data:`MIN_BATCH` lanes run the plain ``vmap``; with ``skip_idle``, not at all
where no lane needs ``fun`` (for a ``fun`` that is no loop stopping at once, e.g. a refresh of
Jacobians, which the plain ``vmap`` would run on every lane; off by default: around the Newton
phase the conditional cost the robust closed loop 10 more kernels to compile). The gathered
loop is compiled at the slot width, apart from the full batch's other calls of the same
functions (measured: about 1.7 s more XLA compile and 1 s more tracing for the single-UGV
closed loop at B = 512), which a small batch does not win back.

:func:`by_batch_size` picks between a per-lane program and a batch-level one by the same
merged batch size (the solver's backtracking: one loop a lane below :data:`MIN_BATCH`, else the
full step on every lane and its halvings compacted).

Each lane takes the same steps as in the plain ``vmap``. Only the batch it is computed in
changes, and that can move the last bit of a result: which lanes XLA's CPU loops compute as
vectors and which as the scalar remainder. (Measured: the thesis grid bitwise the same.) There
is no derivative rule: the wrapped loops run on stopped inputs, and
:func:`jaxugv.ocp.pmp.solve_shooting`'s derivative is the implicit one.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import lax
from jax.custom_batching import custom_vmap

from jaxugv.ocp.lanes import vmap_rule

#: A round gathers up to ``1 / SLOT_FRACTION`` of a batch's lanes into slots (:func:`slot_count`)
SLOT_FRACTION = 8
#: Smaller batches run the plain ``vmap`` (see the module docstring)
MIN_BATCH = 32


def slot_count(batch: int, fraction: int = SLOT_FRACTION) -> int:
    """Slots of a round in a batch of ``batch`` lanes: ``batch / fraction`` rounded up to a
    multiple of 4 (whole CPU vectors of float64); ``batch`` itself below :data:`MIN_BATCH`
    (no rounds)."""
    if batch < MIN_BATCH:
        return batch
    return -(-batch // (4 * fraction)) * 4


def _broadcast(x, batched: bool, size: int):
    """``x`` with the batch axis first (an unbatched one broadcast to ``size``)."""
    return x if batched else jnp.broadcast_to(x, (size, *jnp.shape(x)))


def _gather_run_scatter(fun: Callable, needs: Callable, args: list, skip_idle: bool = False,
                        fraction: int = SLOT_FRACTION):  # fmt: skip
    """``vmap(fun)(*args)`` on ``[B, ...]`` arrays, run only on the lanes that need it."""
    size = jax.tree.leaves(args)[0].shape[0]
    slots = slot_count(size, fraction)
    if slots >= size and not skip_idle:
        return jax.vmap(fun)(*args)
    need = jax.vmap(needs)(*args)
    if slots >= size:
        return lax.cond(jnp.any(need), lambda: jax.vmap(fun)(*args), lambda: args[0])
    state, inputs = args[0], args[1:]

    def one_round(carry):
        """Up to ``slots`` of the lanes still in need, gathered, run, and scattered back."""
        state, need = carry
        used = jnp.arange(slots) < jnp.sum(need)
        lanes = jnp.nonzero(need, size=slots, fill_value=0)[0]
        lanes = jnp.where(used, lanes, jnp.argmin(need))  # left over: one that needs nothing
        take = lambda x: x[lanes]
        out = jax.vmap(fun)(jax.tree.map(take, state), *jax.tree.map(take, inputs))
        rows = jnp.where(used, lanes, size)  # left-over slots are dropped
        state = jax.tree.map(lambda s, o: s.at[rows].set(o, mode="drop"), state, out)
        return state, need.at[rows].set(False, mode="drop")

    return lax.while_loop(lambda c: jnp.any(c[1]), one_round, (state, need))[0]


def _merge(x, batched: bool, size: int):
    """``[size, B, ...]`` (or an unbatched ``[B, ...]``, broadcast) -> ``[size * B, ...]``."""
    if not batched:
        x = jnp.broadcast_to(x, (size, *x.shape))
    return x.reshape(size * x.shape[1], *x.shape[2:])


def compacted(
    fun: Callable, needs: Callable, skip_idle: bool = False, fraction: int = SLOT_FRACTION
) -> Callable:
    """``fun(state, *inputs)`` per lane; under ``vmap``, run only on the lanes where
    ``needs(state, *inputs)`` holds, ``batch / fraction`` of them a round (see the module
    docstring; ``skip_idle`` there). ``fun`` must return its ``state`` unchanged where
    ``needs`` is False."""

    def on_batch(*args):  # args with one leading batch axis, every leaf
        return _gather_run_scatter(fun, needs, list(args), skip_idle, fraction)

    return _batched(fun, on_batch)


def by_batch_size(per_lane: Callable, large: Callable) -> Callable:
    """``per_lane(*args)``; under ``vmap`` (levels merged into one batch of ``B`` lanes, as in
    :func:`compacted`) ``vmap(per_lane)`` below :data:`MIN_BATCH` lanes and ``large(*args)``
    from there on, on arrays with one leading batch axis (every leaf): a batch-level program
    with ``per_lane``'s values, e.g. one that compacts a part of it (where a small batch would
    only pay for the extra program)."""

    def on_batch(*args):
        size = jax.tree.leaves(args)[0].shape[0]
        return jax.vmap(per_lane)(*args) if size < MIN_BATCH else large(*args)

    return _batched(per_lane, on_batch)


def _batched(per_lane: Callable, on_batch: Callable) -> Callable:
    """``per_lane`` on one lane; under ``vmap`` ``on_batch`` on all the lanes at once."""
    flat = custom_vmap(on_batch)
    # a further vmap merges its axis into the batch, so ``on_batch`` sees all the lanes at once
    split = lambda y, size: y.reshape(size, -1, *y.shape[1:])
    flat.def_vmap(vmap_rule(_merge, flat, split))
    fun = custom_vmap(per_lane)
    fun.def_vmap(vmap_rule(_broadcast, flat, lambda y, _: y))
    return fun
