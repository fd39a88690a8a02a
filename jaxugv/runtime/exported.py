"""A disk cache of exported functions: a repeated run deserializes its program instead of tracing.

JAX's persistent compilation cache (``jax_compilation_cache_dir``) skips the XLA compile of a
program seen before, but every process still traces the Python function to find out which
program it is (about 1.5 s for the robust closed loop). :func:`cached_export` skips that too: the
first call with a given input signature exports the function (``jax.export.export``: trace and
lower to StableHLO) and writes the serialized :class:`jax.export.Exported` to ``directory``; a
later process with the same key reads it back (``jax.export.deserialize``) and calls
``jit(exported.call)``, which lowers in milliseconds and, with the compilation cache on, loads
the compiled executable too.

**The key** (sha256, the file name) covers everything that decides the program:

- the source of every ``.py`` file of the ``jaxugv`` package (:func:`source_digest`: any code
  change misses; a file edited while the process runs refuses the cache), the versions of
  python, jax, jaxlib and numpy;
- the backend platform, the local device count and kinds, and the config flags that change
  tracing or lowering (:data:`FLAGS`: ``jax_enable_x64``, promotion modes, PRNG, shardy, ...);
- the caller's static structure ``static`` (for a study: the ``Problem``, the shared fields,
  the metric options, ``metrics_only``, ``record_every``, the device count), described by value
  (:func:`describe`: functions and classes by module and name, and closure cells; a value
  only describable by its address refuses the cache). **Code outside** jaxugv, jax, jaxlib and
  numpy (:data:`VERSIONED`), e.g. a model of your own, refuses the cache: its source, and all
  it calls, is not in the key, so that program is traced as before (never a stale one);
- the input signature: tree structure, shapes, dtypes, weak types. Input shardings are left
  out on purpose: the export sees shapes only (its inputs are unsharded ``ShapeDtypeStruct``),
  so the same entry serves numpy and device arrays.

**Failure falls back to tracing, never to a crash**: an entry whose checksum or deserialization
fails (corrupt, truncated, another format) is exported again and overwritten; a function that
cannot be exported or keyed (a host callback, an unregistered pytree type, a static value
described only by its address) runs as the plain ``jit`` it was, with one warning; a directory
that cannot be written only costs the reuse. Entries are written atomically (temp file and
``os.replace``), so parallel writers leave one whole file.

**Several devices.** A function sharded with ``jax.shard_map`` over a mesh (as
:func:`jaxugv.runtime.sharding.over_devices` builds it, inputs placed with ``jax.device_put``
inside)
exports as one program for that many devices (``Exported.nr_devices``); it is called under
``jax.set_mesh(mesh)``, so ``mesh`` (same axis names and size) must be passed. Such an entry only
serves runs with the same device count (it is part of the key).

Types of the argument and result trees must be registered for serialization; NamedTuples with
:func:`serializable`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import inspect
import logging
import sys
from collections.abc import Callable
from pathlib import Path

import jax
import jaxlib
import numpy as np

from jaxugv.results.store import atomic_write
from jaxugv.runtime import sources

log = logging.getLogger(__name__)

#: packages whose code a key covers: jaxugv by its sources, the others by their versions
VERSIONED = ("jaxugv", "jax", "jaxlib", "numpy")
SUFFIX = ".jaxexport"
MAGIC = b"jaxugv-exported-1\n"  # then sha256(payload), then the serialized Exported
FLAGS = (  # config flags that change what a function traces or lowers to
    "jax_enable_x64",
    "jax_numpy_rank_promotion",
    "jax_numpy_dtype_promotion",
    "jax_default_matmul_precision",
    "jax_default_prng_impl",
    "jax_threefry_partitionable",
    "jax_use_shardy_partitioner",
    "jax_debug_nans",
    "jax_debug_infs",
    "jax_enable_checks",
    "jax_softmax_custom_jvp",
    "jax_export_calling_convention_version",
)


class Unkeyable(TypeError):
    """A static value with no stable description (only its address tells it apart)."""


_SERIALIZABLE: set[type] = set()


def serializable(*types: type) -> None:
    """Register NamedTuple ``types`` for export serialization (once per process; idempotent)."""
    for cls in types:
        if cls not in _SERIALIZABLE:
            name = f"{cls.__module__}.{cls.__qualname__}"
            jax.export.register_namedtuple_serialization(cls, serialized_name=name)
            _SERIALIZABLE.add(cls)


def source_digest() -> str:
    """sha256 of the relative path and contents of every ``.py`` file of the package, read when
    the package started importing (:data:`jaxugv.runtime.sources.DIGEST`).

    Raises:
        Unkeyable: a file was edited since then (:func:`.sources.edited_since_start`): the
            digest may not be the code this process runs, so nothing is read or written.
    """
    edited = sources.edited_since_start()
    if edited:
        shown = ", ".join(edited[:3]) + (f" and {len(edited) - 3} more" if len(edited) > 3 else "")
        raise Unkeyable(f"jaxugv sources edited since this process started ({shown})")
    return sources.DIGEST


def _name(obj) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', type(obj).__name__)}"


def _versioned(obj) -> str:
    """``module.name`` of a function or class whose code the key covers (:data:`VERSIONED`)."""
    name = _name(obj)
    top = (getattr(obj, "__module__", None) or "").split(".")[0]
    if top not in (*VERSIONED, "builtins"):  # its code, and all it calls, would need keying
        raise Unkeyable(f"{name}: code outside {', '.join(VERSIONED)} (e.g. a model of your own)")
    return name


def describe(value) -> str:
    """A description of a static value, the same in every process (no addresses).

    Plain values by ``repr``; tuples, NamedTuples, lists, dicts and dataclasses field by field;
    functions and classes by module and qualified name (their code is in the key through
    :func:`source_digest` or the versions) and closure cells; ``functools.partial`` and
    wrappers (``__wrapped__``) through what they wrap; arrays by dtype, shape and contents.
    Raises :class:`Unkeyable` for code (functions, classes, their instances) outside
    :data:`VERSIONED` and for anything else whose ``repr`` holds an address. (Two lambdas of
    one ``jaxugv`` function share a name: static functions there are module-level ones, the
    model registry's.)
    """
    if value is None or isinstance(value, bool | int | float | complex | str | bytes):
        return repr(value)
    if isinstance(value, type):
        return _versioned(value)
    if isinstance(value, tuple) and hasattr(value, "_fields"):  # NamedTuple
        items = (f"{k}={describe(v)}" for k, v in zip(value._fields, value))
        return f"{_versioned(type(value))}({', '.join(items)})"
    if dataclasses.is_dataclass(value):
        items = (f"{f.name}={describe(getattr(value, f.name))}" for f in dataclasses.fields(value))
        return f"{_versioned(type(value))}({', '.join(items)})"
    if isinstance(value, tuple | list):
        return f"{type(value).__name__}[{', '.join(map(describe, value))}]"
    if isinstance(value, dict):
        items = sorted(f"{describe(k)}: {describe(v)}" for k, v in value.items())
        return f"dict{{{', '.join(items)}}}"
    if isinstance(value, functools.partial):
        kw = describe(dict(value.keywords))
        return f"partial({describe(value.func)}, {describe(value.args)}, {kw})"
    if isinstance(value, np.ndarray | jax.Array | np.generic):
        a = np.asarray(value)
        return f"array({a.dtype}, {a.shape}, {hashlib.sha256(a.tobytes()).hexdigest()})"
    if inspect.isfunction(value) or inspect.ismethod(value):
        fn = getattr(value, "__func__", value)
        text = _versioned(fn)
        if fn.__closure__:
            text += describe(tuple(cell.cell_contents for cell in fn.__closure__))
        if inspect.ismethod(value):
            text += f"@{describe(value.__self__)}"
        return text
    if hasattr(value, "__wrapped__"):
        return f"{type(value).__name__}({describe(value.__wrapped__)})"
    text = repr(value)
    if " at 0x" in text or " object at " in text:
        raise Unkeyable(f"{type(value).__name__} has no stable description: {text[:80]}")
    return text


def environment() -> dict:
    """What besides the caller's structure decides an exported program (part of every key)."""
    devices = jax.local_devices()
    return {
        "jaxugv": source_digest(),
        "python": list(sys.version_info[:2]),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": np.__version__,
        "platform": jax.default_backend(),
        "devices": [len(devices), sorted({d.device_kind for d in devices})],
        "flags": {name: str(getattr(jax.config, name, None)) for name in FLAGS},
    }


def _specs(args: tuple):
    """Unsharded ``ShapeDtypeStruct`` of every leaf (what the export is traced with)."""

    def spec(leaf):
        aval = jax.typeof(leaf)
        return jax.ShapeDtypeStruct(aval.shape, aval.dtype, weak_type=aval.weak_type)

    return jax.tree.map(spec, args)


def signature(args: tuple) -> str:
    """The input signature of ``args``: tree structure and, per leaf, shape, dtype, weak type."""
    leaves, tree = jax.tree.flatten(_specs(args))
    return f"{tree}|" + ";".join(f"{s.shape}{s.dtype}{int(s.weak_type)}" for s in leaves)


def entry_key(args: tuple, static) -> str:
    """sha256 of :func:`environment`, ``describe(static)`` and :func:`signature` of ``args``."""
    text = describe({"environment": environment(), "static": static, "inputs": signature(args)})
    return hashlib.sha256(text.encode()).hexdigest()


def _read(path: Path):
    """The Exported stored at ``path``, or None (missing, or unreadable: a warning)."""
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as err:
        log.warning("exported entry %s unreadable (%s): tracing", path, err)
        return None
    head = len(MAGIC) + 32
    payload = blob[head:]
    if blob[: len(MAGIC)] != MAGIC or blob[len(MAGIC) : head] != hashlib.sha256(payload).digest():
        log.warning("exported entry %s is corrupt (checksum): tracing, then overwriting", path)
        return None
    try:
        return jax.export.deserialize(bytearray(payload))
    except Exception as err:  # any failure of an entry is a miss, never a crash
        log.warning("exported entry %s unreadable (%s): tracing, then overwriting", path, err)
        return None


def load_or_export(fn: Callable, args: tuple, static, directory, *, reuse: bool = True) -> tuple:
    """The Exported of ``fn`` for the signature of ``args``: read from ``directory`` when its
    entry is there and whole, else exported (traced) and written there.

    Args:
        fn: a ``jax.jit`` function (any other traceable callable is wrapped in one).
        args: positional arguments, concrete or ``ShapeDtypeStruct`` (only their avals count).
        static: whatever else decides the program (see :func:`describe`).
        directory: the cache folder (created when an entry is written).
        reuse: False exports (and overwrites) even when an entry is there.

    Returns:
        ``(exported, path, hit)``: ``hit`` is False when ``fn`` was traced.

    Raises:
        Unkeyable: ``static`` has no stable description. Whatever ``jax.export`` raises when
        ``fn`` cannot be exported or serialized.
    """
    path = Path(directory) / f"{entry_key(args, static)}{SUFFIX}"
    exported = _read(path) if reuse else None
    if exported is not None:
        return exported, path, True
    jitted = fn if isinstance(fn, jax.stages.Wrapped) else jax.jit(fn)
    payload = bytes(jax.export.export(jitted)(*_specs(args)).serialize())
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, lambda fh: fh.write(MAGIC + hashlib.sha256(payload).digest() + payload))
    except OSError as err:
        log.warning("exported entry %s not written (%s): it will be traced again", path, err)
    # the deserialized form, as a later hit gets it: one lowering, one compile-cache entry
    return jax.export.deserialize(bytearray(payload)), path, False


def cached_export(fn: Callable, static, directory, mesh=None) -> Callable:
    """``fn``, run from the serialized export of ``directory`` (see the module docstring).

    Each new input signature is loaded or exported once (:func:`load_or_export`) and called as
    ``jit(exported.call)``, under ``jax.set_mesh(mesh)`` when ``mesh`` is given (a function
    sharded over several devices). A loaded entry whose first call fails is exported again
    (and overwritten); a signature that cannot be keyed or exported runs ``fn`` itself (a
    warning says why). Under ``jax_disable_jit`` ``fn`` runs as it is.
    """
    compiled: dict[str, Callable] = {}
    in_mesh = (lambda: jax.set_mesh(mesh)) if mesh is not None else contextlib.nullcontext

    def prepare(args: tuple, reuse: bool = True) -> tuple[Callable, bool]:
        try:
            exported, path, hit = load_or_export(fn, args, static, directory, reuse=reuse)
        except Exception as err:  # not exportable: the plain function, traced as before
            log.warning("%s not exported (%s: %s): tracing", _name(fn), type(err).__name__, err)
            return fn, False
        log.info("exported program %s: %s", "loaded from" if hit else "written to", path)
        jitted = jax.jit(exported.call)

        def run(*args):
            with in_mesh():
                return jitted(*args)

        return run, hit

    def call(*args):
        if jax.config.jax_disable_jit:
            return fn(*args)
        key = signature(args)
        if key in compiled:
            return compiled[key](*args)
        run, hit = prepare(args)
        try:
            out = run(*args)
        except Exception as err:
            if not hit:
                raise
            log.warning("loaded export failed (%s: %s): tracing again", type(err).__name__, err)
            run, _ = prepare(args, reuse=False)
            out = run(*args)
        compiled[key] = run
        return out

    return call


#: The process's folder of the studies' own exported programs (:func:`use_directory`)
_PROCESS_DIRECTORY: list[str | None] = [None]


def use_directory(directory: str | None) -> None:
    """Make ``directory`` the folder of :func:`program`'s exports in this process, unless it
    has one: the first stays, as JAX keeps the first compilation cache it opens
    (:func:`jaxugv.runtime.host.enable_compilation_cache` calls this with its ``exported``
    sub-folder; ``None`` changes nothing)."""
    _PROCESS_DIRECTORY[0] = _PROCESS_DIRECTORY[0] or directory


def process_directory() -> str | None:
    """The folder :func:`use_directory` set (``None``: the process exports nothing)."""
    return _PROCESS_DIRECTORY[0]


def program(fn: Callable, static, mesh=None) -> Callable:
    """``fn`` run from an export in the process's folder (:func:`process_directory`: beside
    the compilation cache a study's ``compilation_cache`` opened), or ``fn`` itself while the
    process has none. ``static`` and ``mesh`` as :func:`cached_export`. The folder is looked up
    at each call, so a program built before the cache opened uses it from then on (what it
    returns is the same bits either way)."""
    exports: dict[str, Callable] = {}

    def call(*args):
        directory = process_directory()
        if directory is None:
            return fn(*args)
        if directory not in exports:
            exports[directory] = cached_export(fn, static, directory, mesh)
        return exports[directory](*args)

    return call
