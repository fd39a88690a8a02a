"""Process-level set-up of the command-line entry points (:mod:`jaxugv.cli`), before any
JAX backend starts.

- :func:`use_host_cores`: on a CPU, XLA runs one vmapped loop on one thread, so the entry points
  expose every core of the process (its CPU affinity, or ``SLURM_CPUS_PER_TASK``) as a JAX
  device (``--xla_force_host_platform_device_count``) and :func:`jaxugv.run_chunked` shards
  each chunk over them. ``JAXUGV_CPU_DEVICES=n`` sets the count (1 turns it off); an
  ``XLA_FLAGS`` that already sets it wins. A job a launcher starts sizes itself in
  :func:`run_job`, from its own cores. On a GPU machine the flag
  only concerns the (unused) host platform. XLA reads the flag when the first backend starts,
  not at ``import jax``, and importing jaxugv starts none (``tests/test_cli.py``).
- :func:`lean_locations`: MLIR locations without Python tracebacks
  (``jax_traceback_in_locations_limit = 0`` unless ``JAX_TRACEBACK_IN_LOCATIONS_LIMIT`` is set):
  a faster cold compile, the same results (bitwise; ``tests/test_exported.py``).
- :func:`enable_compilation_cache`: JAX's persistent compilation cache, so a repeated run with
  the same structure skips the XLA compile. Config key ``compilation_cache`` (a directory;
  null = off). Its sub-folder :func:`export_dir` keeps the serialized chunk programs
  (:mod:`jaxugv.runtime.exported`), so a repeated run skips tracing too.
- :func:`entry_point`: all of the above around an entry point's ``@hydra.main`` function.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from pathlib import Path

LOCATIONS_ENV = "JAX_TRACEBACK_IN_LOCATIONS_LIMIT"

HOST_FLAG = "--xla_force_host_platform_device_count"
OWNER_ENV = "JAXUGV_HOST_DEVICES_BY"  # the pid whose use_host_cores set HOST_FLAG
EXPORTED = "exported"  # sub-folder of the compilation cache: serialized programs

logger = logging.getLogger(__name__)


def host_core_count() -> int:
    """The cores this process may use: ``SLURM_CPUS_PER_TASK`` inside a SLURM job, else the
    size of its CPU affinity mask (``os.sched_getaffinity``: a job pinned to 8 of a node's 64
    cores gets 8), else ``os.cpu_count()`` where the platform has no affinity."""
    slurm = os.environ.get("SLURM_CPUS_PER_TASK", "").strip()
    if slurm.isdigit() and int(slurm) >= 1:
        return int(slurm)
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _without_host_flag(flags: str) -> str:
    return " ".join(f for f in flags.split() if not f.startswith(HOST_FLAG))


def use_host_cores() -> int:
    """Expose this process's cores (:func:`host_core_count`, or ``JAXUGV_CPU_DEVICES``) as JAX
    host devices, before the first backend starts; return the count.

    An ``XLA_FLAGS`` that sets the count wins, unless it was set by this function in another
    process (``JAXUGV_HOST_DEVICES_BY`` names the process): a job that a launcher started
    (submitit on SLURM or locally) inherits the submitting process's environment, and sizes
    itself afresh from its own cores."""
    flags = os.environ.get("XLA_FLAGS", "")
    owner = os.environ.get(OWNER_ENV)
    if HOST_FLAG in flags and owner is not None and owner != str(os.getpid()):
        flags = _without_host_flag(flags)  # the submitting process's count, not this job's
    elif HOST_FLAG in flags:
        return int(flags.split(HOST_FLAG + "=", 1)[1].split()[0])
    wanted = os.environ.get("JAXUGV_CPU_DEVICES")
    count = int(wanted) if wanted else host_core_count()
    if count < 1:
        raise ValueError(f"JAXUGV_CPU_DEVICES = {wanted!r}: must be >= 1")
    os.environ["XLA_FLAGS"] = f"{flags} {HOST_FLAG}={count}".strip() if count > 1 else flags
    os.environ[OWNER_ENV] = str(os.getpid())
    return count


def lean_locations() -> None:
    """No Python tracebacks in the programs' MLIR locations unless the environment sets
    ``JAX_TRACEBACK_IN_LOCATIONS_LIMIT`` (e.g. 10, JAX's default, to see source lines in XLA's
    messages and in profiles): the programs and their results are the same (bitwise), XLA
    compiles the smaller metadata faster."""
    import jax

    if LOCATIONS_ENV not in os.environ:
        jax.config.update("jax_traceback_in_locations_limit", 0)


def entry_point(main):
    """Run the ``@hydra.main`` function ``main`` of a command-line entry point: the host cores
    as devices, lean locations, no TPU-probe noise in the log, then :func:`run_entry_point`."""
    use_host_cores()
    lean_locations()
    logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)
    return run_entry_point(main)


def enable_compilation_cache(path: str | None) -> None:
    """Turn on JAX's persistent compilation cache in ``path`` (``None``: leave it off).

    A process has one such cache: JAX opens the directory of its first compile and keeps it. So
    a cache the process already has (one the user set with ``JAX_COMPILATION_CACHE_DIR``, an
    earlier study's, a test session's) is kept as it is, directory and thresholds; where
    ``path`` is another directory, the log says it was not opened. Pointing JAX's config at
    ``path`` would not move the cache either: it would only change the cache keys of what
    follows (JAX writes the directory into the compile options it hashes)."""
    if path is None:
        return
    import jax

    from jaxugv.runtime import exported

    directory = Path(os.path.expanduser(str(path)))
    exported.use_directory(export_dir(path))  # the studies' own programs go beside it
    current = jax.config.jax_compilation_cache_dir
    if current:
        if Path(os.path.expanduser(current)) != directory:
            logger.info("compilation_cache=%s not opened: the process keeps %s", path, current)
        return
    directory.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def export_dir(path: str | None) -> str | None:
    """The folder of serialized programs in the compilation cache ``path`` (``None``: off),
    the ``export_dir`` of :func:`jaxugv.run_chunked`."""
    if path is None:
        return None
    return str(Path(os.path.expanduser(str(path))) / EXPORTED)


@contextlib.contextmanager
def reported_errors(log: logging.Logger, out_dir: Path):
    """Run an entry point's body; turn its expected failures into one log line and an exit:
    a bad config, a mismatched or unwritable results store, a write that found the disk full
    or the directory read-only (``SystemExit`` with the message), an interrupt (exit 130,
    saying where the finished chunks are and how to resume)."""
    from jaxugv.results.store import StoreError, unwritable
    from jaxugv.studies.config import ConfigError

    try:
        yield
    except ConfigError as err:
        log.error("%s", err)
        raise SystemExit(f"config error: {err}") from None
    except StoreError as err:
        log.error("%s", err)
        raise SystemExit(f"results store: {err}") from None
    except OSError as err:
        message = unwritable(err)
        if message is None:
            raise
        log.error("%s", message)
        raise SystemExit(message) from None
    except KeyboardInterrupt:
        log.error(
            "interrupted: finished chunks are in %s; resume: hydra.run.dir=%s", out_dir, out_dir
        )
        raise SystemExit(130) from None


FULL_ERROR = "HYDRA_FULL_ERROR"  # hydra.main raises its errors instead of printing them


def run_entry_point(main):
    """Call an entry point's ``@hydra.main`` function ``main`` (the scripts' ``__main__``).

    A run directory that hydra cannot write before the task starts (the folder, its log file:
    hydra's "Unable to configure handler 'file'", ``.hydra/``; read-only or full) ends in one
    line naming the path and what to do (``SystemExit``), not in hydra's traceback. hydra
    reports any other error as it does itself; with ``HYDRA_FULL_ERROR=1`` nothing changes.
    """
    previous = os.environ.get(FULL_ERROR)
    if previous == "1":
        return main()
    os.environ[FULL_ERROR] = "1"  # hydra raises: the error is looked at here first
    try:
        return main()
    except Exception as err:
        _restore_env(FULL_ERROR, previous)
        message = _unwritable_cause(err)
        if message is None:
            _hydra_report(err)
        raise SystemExit(f"run directory: {message}") from None
    finally:
        _restore_env(FULL_ERROR, previous)


def _restore_env(name: str, value: str | None) -> None:
    if value is None:
        os.environ.pop(name, None)
    else:
        os.environ[name] = value


def _unwritable_cause(err: BaseException) -> str | None:
    """The message of :func:`jaxugv.results.store.unwritable` for ``err`` or its first explicit
    cause
    (``raise ... from``: hydra raises its log file's ``OSError`` as the cause of a
    ``ValueError``) that is an ``OSError`` of a full or read-only file system, else None."""
    from jaxugv.results.store import unwritable

    seen: set[int] = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, OSError) and unwritable(err):
            return unwritable(err)
        err = err.__cause__
    return None


def _hydra_report(err: Exception) -> None:
    """Report ``err`` as ``hydra.main`` does (message, trimmed traceback, exit status 1)."""
    try:
        from hydra._internal.utils import run_and_report
    except ImportError:  # another hydra: the full traceback
        raise err from None
    tb = err.__traceback__  # from hydra's own call of the app: it trims up to run_job again
    while tb is not None and tb.tb_frame.f_code.co_name != "run_and_report":
        tb = tb.tb_next
    if tb is not None:
        err = err.with_traceback(tb.tb_next)

    def again():
        raise err

    run_and_report(again)
    raise err


def run_job(run, cfg, log: logging.Logger, keys=None):
    """The body of an entry point's ``@hydra.main``: the overrides checked against ``keys``
    (:class:`jaxugv.studies.overrides.Keys`: none ignored), then ``run(plain config, hydra's run
    directory)`` inside :func:`reported_errors`; returns what ``run`` returns."""
    from hydra.core.hydra_config import HydraConfig
    from jax._src import xla_bridge
    from omegaconf import OmegaConf

    from jaxugv.studies.overrides import Keys, check_hydra_job

    if not xla_bridge.backends_are_initialized():  # a launcher's job process: size it here
        use_host_cores()
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    with reported_errors(log, out_dir):
        check_hydra_job(keys or Keys(entry=Path(sys.argv[0]).name))
        return run(OmegaConf.to_container(cfg, resolve=True), out_dir)
