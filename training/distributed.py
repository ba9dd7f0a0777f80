"""Ray, the optional scale-out extra (``pip install 'rover-fdir[ray]'``): shards as Ray tasks.

:class:`RayBackend` is a :class:`training.datasets.ShardBackend`: each missing shard becomes one
Ray task running :func:`training.datasets.make_shard`, which returns the shard's Parquet bytes;
the calling process stores them (checksum, atomic rename) as each task finishes.  So the files
are byte-identical to the local backend's for the same seeds whatever the number of workers,
the workers need no shared disk, and a worker killed mid-shard costs only that task, which Ray
runs again (``max_retries``): nothing is lost, and nothing is written twice.

Where Ray runs: in a session already open in this process (``ray.init`` by the caller), else on
the cluster at ``address`` (``auto`` for the one this machine belongs to, ``ray://HOST:10001``
for a remote one; ``RAY_ADDRESS`` is honoured as Ray honours it), else on a new local instance
that lives as long as the generation.  Every node must have this version of rover-fdir
installed: a shard made by another version carries another fingerprint and is refused.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from types import ModuleType

from rover_fdir_env.plumbing import ClusterError, check_count, reason, require_extra
from training.datasets import DatasetConfig, make_shard, warm_up

INSTALL_PURPOSE = "the Ray backend"
USAGE_STATS = "RAY_USAGE_STATS_ENABLED"
CLIENT_ATTEMPTS = 3  # connections tried through Ray Client (ray://) before giving up


@contextlib.contextmanager
def ray_session(address: str | None = None, num_cpus: int | None = None) -> Iterator[ModuleType]:
    """Yield the ``ray`` module, connected as the module docstring says; a session opened here
    is shut down on exit.  ``num_cpus`` sizes a new local instance only."""
    ray = require_extra("ray", "ray", INSTALL_PURPOSE)
    if ray.is_initialized():
        yield ray
        return
    target = address or os.environ.get("RAY_ADDRESS")
    if target:
        _check_reachable(target)
    # A local instance made for one command reports no usage statistics to Ray's servers
    # unless the user asked for it (RAY_USAGE_STATS_ENABLED=1); its processes read the
    # variable as they start.
    quiet = {} if target or USAGE_STATS in os.environ else {USAGE_STATS: "0"}
    for attempt in range(1, CLIENT_ATTEMPTS + 1):
        try:
            with environment(**quiet):
                ray.init(
                    # "local" starts a new instance even on a machine where `ray start` left
                    # a cluster, which a bare ray.init() would join.
                    address=target or "local",
                    num_cpus=None if target else num_cpus,
                    include_dashboard=False,
                    logging_level=logging.WARNING,
                )
            break
        except ConnectionError as error:
            # Ray Client starts a server process per connection, which can fail to come up
            # on a loaded head node; a new connection gets a new one.
            ray.shutdown()  # drop what the failed connection left behind
            lines = [line.strip() for line in str(error).splitlines() if line.strip()]
            if not (target or "").startswith("ray://") or attempt == CLIENT_ATTEMPTS:
                raise ConnectionError(
                    f"Ray at {target or 'a new local instance'} refused the connection: "
                    f"{lines[-1] if lines else type(error).__name__}"
                ) from None
    try:
        yield ray
    finally:
        ray.shutdown()


@contextlib.contextmanager
def environment(**variables: str) -> Iterator[None]:
    """Set environment variables for the duration of the block."""
    previous = {name: os.environ.get(name) for name in variables}
    os.environ.update(variables)
    try:
        yield
    finally:
        for name, value in previous.items():
            if value is None:
                os.environ.pop(name)
            else:
                os.environ[name] = value


def starts_locally(address: str | None) -> bool:
    """Whether Ray runs on this machine: no ``address`` and no ``RAY_ADDRESS``."""
    return address is None and not os.environ.get("RAY_ADDRESS")


def _check_reachable(address: str) -> None:
    """Fail fast on ``HOST:PORT`` (or ``ray://HOST:PORT``) that nothing listens on: ``ray.init``
    would retry such an address for minutes before giving up."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        return  # "auto", "local" and other forms Ray resolves itself
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=10.0).close()
    except OSError as error:
        raise ConnectionError(f"no Ray cluster answers at {address}: {reason(error)}") from None


@dataclass(frozen=True)
class RayBackend:
    """Shards as Ray tasks of one CPU each, at most ``workers`` at once (default: every CPU of
    the cluster); a task whose worker dies is run again up to ``max_retries`` times."""

    address: str | None = None
    workers: int | None = None
    max_retries: int = 3

    def __post_init__(self) -> None:
        if self.workers is not None:
            check_count("RayBackend.workers", self.workers)
        check_count("RayBackend.max_retries", self.max_retries, minimum=0)
        require_extra("ray", "ray", INSTALL_PURPOSE)  # say so now, before any work

    def make_shards(
        self, config: DatasetConfig, shards: Sequence[int]
    ) -> Iterator[tuple[int, bytes]]:
        """Yield each shard as its task finishes.  A shard whose worker was lost more than
        ``max_retries`` times does not stop the others: every shard that can be made is
        yielded (and so stored) before :class:`ClusterError` names the lost ones."""
        if not shards:
            return
        with ray_session(self.address, self.workers) as ray:
            if starts_locally(self.address):
                warm_up(config)
            task = ray.remote(make_shard).options(
                num_cpus=1, max_retries=self.max_retries, retry_exceptions=False
            )
            limit = self.workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
            mapping = config.to_mapping()
            queue, pending, lost = list(shards), {}, {}
            try:
                while queue or pending:
                    while queue and len(pending) < limit:
                        shard = queue.pop(0)
                        pending[task.remote(mapping, shard, 1)] = shard
                    (ready,), _ = ray.wait(list(pending), num_returns=1)
                    shard = pending.pop(ready)
                    try:
                        data = ray.get(ready)
                    except ray.exceptions.RayTaskError as error:
                        if isinstance(error.cause, ValueError):  # the same for every shard
                            raise error.cause from None
                        raise ClusterError(f"shard {shard} failed: {reason(error)}") from None
                    except ray.exceptions.RayError as error:
                        lost[shard] = reason(error)
                        continue
                    yield shard, data
            finally:
                for ref in pending:
                    ray.cancel(ref, force=True)
            if lost:
                first = min(lost)
                raise ClusterError(
                    f"{len(lost)} shard(s) lost their Ray worker more than {self.max_retries} "
                    f"times (shards {sorted(lost)}; shard {first}: {lost[first]}); the others "
                    "are stored, and running the generation again makes only the lost ones"
                )
