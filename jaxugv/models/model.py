"""Vehicle models as data: :class:`Model` and the registry of models by name.

A model owns everything that is specific to a vehicle: the vector field ``f(s, u, w, d)``, the
names of its states, controls and disturbances, the planar position, how a formation slot
becomes a reference state, where an APF force enters the prediction model, which control's
magnitude is the "consumption", its default weights, initial states and master reference, and
the linearised channels of the critical-gamma analysis. The solver, the closed loop, the
metrics and the results store only go through it, so a new vehicle is one module that builds a
:class:`Model`: registered in Python with :func:`register`, or, to select it from the command
line (``model=<name>``), declared by the user's package as an entry point of the group
:data:`PLUGIN_GROUP`. ``thesis`` (SPEC §1, :mod:`jaxugv.models.dynamics`) and ``unicycle`` (SPEC
§10,
:mod:`jaxugv.models.unicycle`) are built in.

Conventions: ``s [nx]`` state, ``u [nu]`` control, ``w [nw]`` disturbance, ``d [nx]`` exogenous
additive term of the vector field (the APF push). The solver relies on ``f`` being affine in
``u`` and in ``w`` (the saddle point is then one reverse pass, :func:`jaxugv.ocp.pmp.saddle_point`).
A model is static (hashable, part of :class:`jaxugv.Problem`): its functions are traced once.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from jaxugv._types import Array

#: ``(A, B, D, Q, R, P)`` of one linearised channel game ``edot = A e + B u + D w``.
Channel = tuple


@dataclass(frozen=True, eq=False)
class Model:
    """A vehicle model (see the module docstring). Compared and hashed by identity.

    Fields:
        name: registry name (``model=<name>`` on the command line).
        states, controls, disturbances: component names (``err_<state>`` metric columns).
        vector_field: ``f(s [nx], u [nu], w [nw], d [nx]) -> sdot [nx]``.
        position: ``p(s [..., nx]) -> [..., 2]`` planar position.
        heading: index of the heading angle in ``s`` (the formation turns with the master;
            ``None``: a model without heading, the formation keeps the world axes).
        slot_reference: ``(slots [K, 2], master_state [nx]) -> [K, nx]``: the reference state
            of a follower whose slot (world frame) is ``slots[k]``.
        apf_states: for each component of the planar APF force, the state equation it is
            added to in the prediction model (``None``: not applied).
        consumption_control: the control whose ``|u|`` the consumption integrates.
        Q, R, P: default diagonal weights; master_ref: default master reference.
        initial_states: ``n_agents -> [N, nx]`` default initial states.
        channels: ``(Q, R, P, heading_ref) -> {name: (A, B, D, Qc, Rc, Pc)}`` linearised channel
            games about a reference at rest (critical gamma, SPEC §3), or ``None``.
        lanes_last: the vector field broadcasts over trailing axes (``s[i]`` is component
            ``i``, results stacked on axis 0), so the solver may evaluate a batch of lanes as
            ``s [nx, B]`` (:mod:`jaxugv.ocp.lanes`; faster on the CPU), and reads ``s``, ``u``
            and ``w`` by component only, so multiple shooting may pass them as tuples of rows
            (``jaxugv.ocp.pmp.augmented_field(rows=True)``; ``d`` stays an array). Declare it
            only for such a field; ``tests/test_lanes.py`` checks the built-in ones against
            ``vmap``, given arrays and given rows.
    """

    name: str
    states: tuple[str, ...]
    controls: tuple[str, ...]
    disturbances: tuple[str, ...]
    vector_field: Callable[..., Array]
    position: Callable[[Array], Array]
    heading: int | None
    slot_reference: Callable[[Array, Array], Array]
    apf_states: tuple[int | None, int | None]
    consumption_control: int
    Q: tuple[float, ...]
    R: tuple[float, ...]
    P: tuple[float, ...]
    master_ref: tuple[float, ...]
    initial_states: Callable[[int], np.ndarray]
    channels: Callable[..., dict[str, Channel]] | None = None
    lanes_last: bool = False

    def __post_init__(self):
        nx, nu = len(self.states), len(self.controls)
        for key, value, n in (("Q", self.Q, nx), ("P", self.P, nx), ("R", self.R, nu)):
            if len(value) != n:
                raise ValueError(f"model {self.name!r}: {key} = {value!r} must have {n} entries")
        if len(self.master_ref) != nx:
            raise ValueError(f"model {self.name!r}: master_ref = {self.master_ref!r}: {nx} entries")
        indices = {
            "heading": (self.heading, nx),
            "consumption_control": (self.consumption_control, nu),
        }
        for key, (index, n) in indices.items():
            if index is not None and not 0 <= index < n:
                raise ValueError(f"model {self.name!r}: {key} = {index!r}: must be in 0..{n - 1}")
        if len(self.apf_states) != 2 or any(
            i is not None and not 0 <= i < nx for i in self.apf_states
        ):
            raise ValueError(
                f"model {self.name!r}: apf_states = {self.apf_states!r}: two state indices "
                f"(or None) in 0..{nx - 1}"
            )
        shape = np.shape(self.initial_states(2))
        if shape != (2, nx):
            raise ValueError(
                f"model {self.name!r}: initial_states(2) has shape {shape}, expected (2, {nx})"
            )

    def __call__(self, s: Array, u: Array, w: Array, d: Array) -> Array:
        """The vector field ``f(s, u, w, d)``."""
        return self.vector_field(s, u, w, d)

    @property
    def nx(self) -> int:
        return len(self.states)

    @property
    def nu(self) -> int:
        return len(self.controls)

    @property
    def nw(self) -> int:
        return len(self.disturbances)

    @property
    def error_names(self) -> tuple[str, ...]:
        """Metric names of the final errors, ``err_<state>`` in state order."""
        return tuple(f"err_{name}" for name in self.states)

    def apf_push(self, force: Array) -> Array:
        """The exogenous term ``d [N, nx]`` of a planar APF force ``[N, 2]`` (prediction model)."""
        d = jnp.zeros((*force.shape[:-1], self.nx), force.dtype)
        for component, state in enumerate(self.apf_states):
            if state is not None:
                d = d.at[..., state].set(force[..., component])
        return d


_REGISTRY: dict[str, Model] = {}

#: The entry-point group of model plugins: a package declares ``<name> = "pkg.module:OBJ"``
#: (``OBJ`` a :class:`Model` named ``<name>``, or a function of no arguments returning one), and
#: ``model=<name>`` loads it. Nothing else is imported because a config value says so.
PLUGIN_GROUP = "jaxugv.models"


class PluginError(ValueError):
    """A model plugin that cannot be loaded, or that does not give the model it names."""


def plugin_names() -> tuple[str, ...]:
    """Names of the installed model plugins (group :data:`PLUGIN_GROUP`), none of them loaded."""
    from importlib.metadata import entry_points

    return tuple(sorted({ep.name for ep in entry_points(group=PLUGIN_GROUP)}))


def _load_plugin(name: str) -> Model | None:
    """Load and register the plugin ``name``; ``None`` when no installed package declares it."""
    from importlib.metadata import entry_points

    found = [ep for ep in entry_points(group=PLUGIN_GROUP) if ep.name == name]
    if not found:
        return None
    ep = found[0]
    try:
        obj = ep.load()
        model = obj if isinstance(obj, Model) else obj()
    except Exception as err:  # a plugin's import or factory error, reported with its name
        raise PluginError(f"plugin {ep.value!r} ({PLUGIN_GROUP}) failed to load: {err!r}") from err
    if not isinstance(model, Model) or model.name != name:
        raise PluginError(
            f"plugin {ep.value!r} ({PLUGIN_GROUP}) must give a jaxugv.Model named {name!r}, "
            f"got {model!r:.80}"
        )
    return register(model)


def register(model: Model) -> Model:
    """Add ``model`` to the registry under its name (replacing a model of the same name)."""
    _REGISTRY[model.name] = model
    return model


def model_names() -> tuple[str, ...]:
    """Names of the registered models and of the installed plugins (not yet loaded)."""
    return tuple(dict.fromkeys((*_REGISTRY, *plugin_names())))


def get_model(name: str | Model) -> Model:
    """The registered model ``name``, or the installed plugin of that name (loaded and
    registered on first use); a :class:`Model` is returned as it is."""
    if isinstance(name, Model):
        return name
    model = _REGISTRY.get(name) or _load_plugin(name)
    if model is None:
        raise KeyError(f"model = {name!r}: unknown; registered: {', '.join(model_names())}")
    return model
