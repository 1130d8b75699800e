"""One run over many processes (hosts): joining JAX's distributed runtime, and the few collectives the CLIs need.

A multi-process run is started by launching the same command once per process with a
coordinator address, the number of processes and each one's id: as flags, as the environment
variables ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``, or from
SLURM's variables under ``srun`` (JAX's own cluster detection).  After :func:`initialize`,
``jax.devices()`` lists every process's devices, so the meshes built by
:func:`amodjax.eval.evaluation.episode_sharding` span all hosts; each process runs the episodes
that fall on its own devices.  Process 0 alone writes files and prints results.  Every run starts with
the same checks on all processes: that each parsed its options (:func:`parse_args_together`), then that
they are the same options (:func:`check_same_options`).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys

import jax
import numpy as np
from jax.experimental import multihost_utils

ENV_VARS = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")
JOIN_TIMEOUT_VAR = "AMODJAX_JOIN_TIMEOUT_S"  # how long a process waits for the others to start (default: JAX's 300)
# Options that may differ between processes: where each joins, where each host keeps the city files, and
# whether a progress bar is drawn (process 0 alone draws it)
PER_PROCESS = ("coordinator", "num_processes", "process_id", "data_dir", "progress")


def add_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("multi-process runs (jax.distributed; see the README)")
    g.add_argument("--coordinator", metavar="HOST:PORT",
                   help="address of process 0's coordinator (default $JAX_COORDINATOR_ADDRESS; under srun: SLURM's)")
    g.add_argument("--num-processes", type=int, help="processes in the run (default $JAX_NUM_PROCESSES)")
    g.add_argument("--process-id", type=int, help="this process's id in [0, num-processes) (default $JAX_PROCESS_ID)")


class RefusedElsewhere(Exception):
    """Another process of the run could not parse its options: every process stops, with no further collective."""


def parse_args_together(parse, argv=None) -> argparse.Namespace:
    """``parse(argv)``; when it fails (argparse exits) in a multi-process run, this process still joins the run to
    say so, so that the others stop at once (:func:`initialize` raises :class:`RefusedElsewhere` there) instead of
    waiting for it until the join timeout."""
    try:
        return parse(argv)
    except SystemExit as e:
        if e.code not in (0, None):  # not --help
            p = argparse.ArgumentParser(add_help=False, exit_on_error=False)  # parse() said what is wrong
            add_args(p)
            try:
                initialize(p.parse_known_args(argv)[0], parsed=False)
            except (argparse.ArgumentError, SystemExit, ValueError, RefusedElsewhere):
                pass  # a single process, an unusable setup, or told already: nothing more to say
        raise


def _under_srun() -> bool:
    return int(os.environ.get("SLURM_NTASKS", "1")) > 1 and "SLURM_STEP_NODELIST" in os.environ


def initialize(args: argparse.Namespace, parsed: bool = True) -> int:
    """Join the multi-process run the flags or the environment describe (if any); the number of processes.

    Raises ``ValueError`` naming what is missing or out of range (before contacting anyone), and
    :class:`RefusedElsewhere` when a process of the run joined only to say that its options did not parse
    (``parsed=False``, :func:`parse_args_together`).
    """
    processes = _join(args)
    if processes > 1 and not all_agree(parsed):  # the first collective of every run
        raise RefusedElsewhere("another process of the run could not parse its options (see its output)")
    return processes


def _join(args: argparse.Namespace) -> int:
    """:func:`initialize` up to joining: the number of processes."""
    given = {"coordinator": args.coordinator or os.environ.get(ENV_VARS[0]),
             "num_processes": args.num_processes, "process_id": args.process_id}
    for name, var in (("num_processes", ENV_VARS[1]), ("process_id", ENV_VARS[2])):
        if given[name] is None and os.environ.get(var):
            try:
                given[name] = int(os.environ[var])
            except ValueError:
                raise ValueError(f"${var} must be an integer, got {os.environ[var]!r}") from None
    if all(v is None for v in given.values()):
        if not _under_srun():
            return 1
        jax.distributed.initialize(cluster_detection_method="slurm")
        return jax.process_count()
    missing = [f"--{k.replace('_', '-')}" for k, v in given.items() if v is None]
    if missing:
        raise ValueError(f"a multi-process run needs --coordinator, --num-processes and --process-id "
                         f"(or ${', $'.join(ENV_VARS)}): {', '.join(missing)} missing")
    if given["num_processes"] < 1 or not 0 <= given["process_id"] < given["num_processes"]:
        raise ValueError(f"--process-id must be in [0, --num-processes); got {given['process_id']} of "
                         f"{given['num_processes']}")
    if given["num_processes"] > 1:
        timeout = os.environ.get(JOIN_TIMEOUT_VAR, "300")
        if not timeout.isdigit() or int(timeout) < 1:
            raise ValueError(f"${JOIN_TIMEOUT_VAR} must be a whole number of seconds >= 1, got {timeout!r}")
        timeout = int(timeout)
        # JAX aborts the process when the others do not come in time (no exception to catch): say so first
        print(f"process {given['process_id']} of {given['num_processes']}: joining the run at {given['coordinator']} "
              f"(waiting {timeout} s, and JAX's few more, for the others to start; ${JOIN_TIMEOUT_VAR} sets it)",
              file=sys.stderr,
              flush=True)
        jax.distributed.initialize(given["coordinator"], given["num_processes"], given["process_id"],
                                   initialization_timeout=timeout)
    return given["num_processes"]


def differing_options(args: argparse.Namespace, unread: tuple[str, ...] = ()) -> list[str]:
    """The options whose values are not the same on every process (empty on one process).

    Every process must build the same run: another city, seed or episode count on one of them would mix
    their episodes into one result or stop a collective with a runtime error.  One all-gather of a
    4-byte digest per option (argparse's names) tells which differ, on every process alike.  ``unread``: options
    only process 0 uses (files it alone writes), which may differ.
    """
    if jax.process_count() == 1:
        return []
    names = sorted(k for k in vars(args) if k not in PER_PROCESS + unread)
    digests = np.array([np.frombuffer(hashlib.sha256(repr(getattr(args, k)).encode()).digest()[:4], "<i4")[0]
                        for k in names], np.int32)
    if len(set(stack_processes(np.int32(len(names))).tolist())) > 1:
        return ["(the processes run different commands)"]
    gathered = stack_processes(digests)  # (processes, options)
    return [f"--{k.replace('_', '-')}" for k, column in zip(names, gathered.T, strict=True) if len(set(column)) > 1]


def is_main() -> bool:
    """Whether this process writes files and prints (process 0, or the only one)."""
    return jax.process_index() == 0


def put(tree, sharding):
    """``tree``'s leaves placed with ``sharding``, which may span other processes' devices.

    Values go through the host (NumPy; PRNG keys as key data), the form in which JAX accepts
    data for devices of other processes (it checks that every process passes the same value).
    Leaves already placed so are returned as they are; traced leaves get a sharding constraint.
    """

    def one(x):
        if isinstance(x, jax.core.Tracer):
            return jax.lax.with_sharding_constraint(x, sharding)
        if isinstance(x, jax.Array) and x.sharding == sharding:
            return x
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(one(jax.random.key_data(x)), impl=jax.random.key_impl(x))
        return jax.device_put(np.asarray(x), sharding)

    return jax.tree.map(one, tree)


def fetch(tree):
    """Every leaf (a ``jax.Array``, maybe sharded over several processes' devices) whole, as NumPy, on every process."""
    if jax.process_count() == 1:
        return jax.tree.map(np.asarray, tree)
    return jax.tree.map(
        lambda x: np.asarray(x if x.is_fully_addressable else multihost_utils.process_allgather(x, tiled=True)), tree)


def stack_processes(tree):
    """Each process's leaves (same shapes everywhere) stacked along a new leading axis of length ``process_count``."""
    if jax.process_count() == 1:
        return jax.tree.map(lambda x: np.asarray(x)[None], tree)
    return jax.tree.map(lambda x: np.asarray(multihost_utils.process_allgather(np.asarray(x))), tree)


def all_agree(ok: bool) -> bool:
    """True on every process when ``ok`` is true on every process (one all-gather)."""
    if jax.process_count() == 1:
        return ok
    return bool(np.all(multihost_utils.process_allgather(np.asarray(ok, np.int32))))


def check_same_options(args: argparse.Namespace, unread: tuple[str, ...] = ()) -> None:
    """``ValueError`` on every process, naming them, when the processes were given different options
    (but ``unread``, :func:`differing_options`)."""
    differ = differing_options(args, unread)
    if differ:
        flags = {"data_dir": "--data-dir", "progress": "--no-progress"} | {k: f"--{k}" for k in unread}
        free = [flag for k, flag in flags.items() if k in vars(args)]
        raise ValueError(f"the processes of the run were started with different {', '.join(differ)} (as given, "
                         f"defaults spelled out included): every process needs the same command, but for "
                         f"--process-id{''.join(', ' + f for f in free)}")
