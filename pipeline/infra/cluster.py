"""The job fan-out of the stages whose runs are independent (`ccwnet`, `evaluate`): local
processes (`pipeline.infra.parallel`, the default) or a Ray cluster.

The backend is the environment's `PARALLEL` (`make ccwnet PARALLEL=ray`): `local` or `ray`. With
Ray, the jobs go to the cluster that `RAY_ADDRESS` names (`ray start --head` prints it), or to a
local Ray started for the stage with `workers` CPUs. Every Ray worker is an actor that builds
the stage's state once (`make_state(*args)`, as a local worker does) and runs the jobs it is
handed; results come back in job order, so a stage's outputs are the same on either backend.
The nodes of a cluster need the project installed (`pip install -e .[cluster]`) and the data
folder at the same path.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Callable, Iterator, Sequence
from typing import Any
from urllib.parse import urlsplit

from pipeline.infra.cli import StageError
from pipeline.infra.parallel import FanOut, counted, imap_jobs

__all__ = ["BACKENDS", "ClusterError", "backend", "connect", "fan_out"]

BACKENDS = ("local", "ray")
"""The values `PARALLEL` may take."""
_PROBE_S = 5.0


class ClusterError(StageError):
    """The chosen backend cannot run: a one-line reason for the user."""


def backend() -> str:
    """The backend the environment asks for (`PARALLEL`, default local)."""
    name = os.environ.get("PARALLEL", "") or "local"
    if name not in BACKENDS:
        raise ClusterError(f"PARALLEL={name!r} is not a backend; use one of: {', '.join(BACKENDS)}")
    return name


def _probe(address: str) -> None:
    """Fail in one line, within seconds, when nothing listens at a host:port address (Ray
    itself retries for minutes)."""
    if address in ("auto", "local"):
        return
    parts = urlsplit(address if "://" in address else f"ray://{address}")
    if parts.hostname is None or parts.port is None:
        raise ClusterError(f"RAY_ADDRESS={address!r} is not host:port (or ray://host:port)")
    try:
        socket.create_connection((parts.hostname, parts.port), timeout=_PROBE_S).close()
    except OSError as err:
        raise ClusterError(
            f"RAY_ADDRESS={address!r} is unreachable ({err.strerror or err}); start "
            f"the cluster with `ray start --head` or unset RAY_ADDRESS"
        ) from None


def connect(workers: int) -> None:
    """Start or join Ray for a stage when the backend is ray (nothing for local)."""
    if backend() != "ray":
        return
    try:
        import ray
    except ImportError:
        raise ClusterError("PARALLEL=ray needs Ray: pip install -e '.[cluster]'") from None
    if ray.is_initialized():
        return
    address = os.environ.get("RAY_ADDRESS", "")
    if address:
        _probe(address)
    quiet = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    try:
        if address:
            ray.init(address=address, **quiet)
        else:
            ray.init(num_cpus=max(1, workers), **quiet)
    except (ConnectionError, RuntimeError, ValueError) as err:
        raise ClusterError(f"Ray did not start: {str(err).splitlines()[0]}") from None


class _Worker:
    """A Ray actor holding one worker's state (the remote twin of a pool process)."""

    def __init__(self, make_state: Callable[..., Any] | None, args: tuple) -> None:
        self.state = make_state(*args) if make_state is not None else None

    def run(self, fn: Callable[[Any, Any], Any], job: Any) -> Any:
        return fn(self.state, job)


def _ray_jobs(work: FanOut) -> Iterator[Any]:
    """fan_out's Ray path: one actor per worker, results in job order."""
    import ray
    from ray.util import ActorPool

    actor = ray.remote(num_cpus=1)(_Worker)
    actors = [actor.remote(work.make_state, work.args) for _ in range(work.processes)]
    try:
        yield from counted(
            work,
            ActorPool(actors).map(lambda a, job: a.run.remote(work.fn, job), work.jobs),
            " (ray)",
        )
    finally:
        for a in actors:
            ray.kill(a)


def fan_out(
    fn: Callable[[Any, Any], Any],
    jobs: Sequence[Any],
    workers: int,
    desc: str,
    unit: str,
    make_state: Callable[..., Any] | None = None,
    args: tuple = (),
) -> Iterator[Any]:
    """fn(state, job) for every job, in job order, on the backend `PARALLEL` names (see the
    module docstring), with a progress bar (the fields of pipeline.infra.parallel.FanOut)."""
    work = FanOut(fn, jobs, workers, desc, unit, make_state, args)
    if backend() == "local":
        yield from imap_jobs(work)
        return
    connect(workers)
    yield from _ray_jobs(work)
