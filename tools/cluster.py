"""Ray for `tether sweep`, `tether fuzz --ray` and `tether eval --matrix --ray`: a local instance on 127.0.0.1
by default, or an existing cluster.

Ray is an optional dependency (``pip install -e '.[ray]'``); without it the commands say how to install it
(or, for sweeps, to run the grid in one process with ``--serial``).

The local instance tether starts binds 127.0.0.1 only, has no dashboard, sends no usage stats
(``RAY_USAGE_STATS_ENABLED=0``, set before Ray starts so that its processes inherit it), a small object
store (results are small JSON-able dicts; artifacts go to disk, not through Ray) and ``num_cpus`` CPUs;
it is shut down when the command ends. ``--address`` connects to a cluster that already runs instead
(``auto``, ``HOST:PORT`` of a ``ray start --head``, or a ``ray://`` client address); every node of it
needs tether installed (the tasks import it) and the output directory on a shared filesystem.
"""

from __future__ import annotations

import os
import platform
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from tether.tools.cli import CommandError

RAY_INSTALL_HINT = "pip install 'ray==2.60.0' (in a checkout: pip install -e '.[ray]')"
#: the local instance's object store: task results are small dicts, so the 75 MiB minimum would do
LOCAL_OBJECT_STORE_BYTES = 128 * 1024**2


#: set before Ray is imported, this makes Ray take 127.0.0.1 as the node's address, and its servers then listen
#: on 127.0.0.1 only (otherwise they listen on every interface, whatever ``_node_ip_address`` says)
LOOPBACK_ONLY_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}


def ray_installed() -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec("ray") is not None
    except (ImportError, ValueError):  # a broken or blocked ray module counts as not installed
        return False


def import_ray(what: str, *, local: bool = False) -> Any:
    """The ``ray`` module, or CommandError saying how to install it (``what`` names the option needing it).

    ``local``: for a local instance, bound to 127.0.0.1 only (see ``LOOPBACK_ONLY_ENV``)."""
    if not ray_installed():
        raise CommandError(f"{what} needs Ray, which is not installed: {RAY_INSTALL_HINT}")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if local:
        os.environ.update(LOOPBACK_ONLY_ENV)
    import ray
    import ray._private.ray_constants as ray_constants

    if local:  # when ray was imported before: the constant is read when the node's address is looked up
        ray_constants.ENABLE_RAY_CLUSTER = False
    return ray


def check_address(address: str | None) -> str | None:
    """``--address`` as given (None: a local instance), or CommandError for an empty or malformed one."""
    if address is None:
        return None
    if address == "auto" or address.startswith("ray://"):
        return address
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise CommandError(f"--address {address!r}: expected auto, HOST:PORT or ray://HOST:PORT")
    return address


def add_ray_arguments(p: Any, per_task: str) -> None:
    """``--ray``, ``--address`` and ``--workers`` for a command whose ``per_task`` items become Ray tasks."""
    p.add_argument("--ray", action="store_true", help=f"run the {per_task} as Ray tasks (one CPU each)")
    p.add_argument("--address", metavar="ADDR", help="with --ray: an existing cluster (auto | HOST:PORT | "
                                                     "ray://HOST:PORT; default: a local instance on 127.0.0.1)")
    p.add_argument("--workers", type=int, metavar="N", help=f"with --ray on a local instance: {per_task} at a time "
                                                            "(default: this machine's CPUs)")


def ray_arguments(args: Any) -> str | None:
    """The checked ``--address`` (None: a local instance) of :func:`add_ray_arguments`'s options."""
    if (args.address or args.workers is not None) and not args.ray:
        raise CommandError("--address and --workers go with --ray")
    if args.workers is not None and args.workers < 1:
        raise CommandError("--workers must be >= 1")
    return check_address(args.address)


@contextmanager
def ray_session(address: str | None, num_cpus: int | None, *, what: str = "--ray") -> Iterator[Any]:
    """Connect to Ray for the duration of the block: ``address`` None starts a local instance with ``num_cpus``."""
    ray = import_ray(what, local=address is None)
    common = {"log_to_driver": False, "logging_level": "ERROR", "configure_logging": True}
    try:
        if address is None:
            # "local": a new instance even when another one runs on this machine (None would join that one)
            # workers at nice 0, as `tether train` runs (Ray's default of 15 starves them beside any other job)
            ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, _node_ip_address="127.0.0.1",
                     object_store_memory=LOCAL_OBJECT_STORE_BYTES, _system_config={"worker_niceness": 0}, **common)
        else:
            ray.init(address=address, **common)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        where = "a local Ray instance" if address is None else f"--address {address}"
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        hint = ""
        if address is not None and "RAY_AUTH_MODE" not in os.environ:  # Ray does not send its token to an address
            hint = ("; a cluster with token authentication (Ray's default) needs RAY_AUTH_MODE=token and the "
                    "head's token (RAY_AUTH_TOKEN, or ~/.ray/auth_token)")
        raise CommandError(f"cannot start or reach {where}: {first}{hint}") from None
    if address is None and any(n["address"] != "127.0.0.1" for n in cluster_nodes(ray)):
        ray.shutdown()
        raise CommandError("the local Ray instance did not bind to 127.0.0.1 only; not running on it")
    try:
        yield ray
    finally:
        ray.shutdown()


def cluster_cpus(ray: Any) -> int:
    """The CPUs the connected cluster offers in all."""
    return int(ray.cluster_resources().get("CPU", 0))


def cluster_nodes(ray: Any) -> list[dict[str, Any]]:
    """The live nodes of the connected cluster: id, address and CPUs (their CPU models come from tasks run there)."""
    return [{"node_id": n["NodeID"], "address": n.get("NodeManagerAddress"), "cpus": n.get("Resources", {}).get("CPU")}
            for n in ray.nodes() if n.get("Alive")]


def cpu_model() -> str:
    """This machine's CPU model (``model name`` in /proc/cpuinfo; the platform's processor string elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def node_info() -> dict[str, Any]:
    """Where this process runs: the Ray node id (None outside Ray), the CPU model and the CPU count."""
    node_id = None
    try:
        import ray

        if ray.is_initialized():
            node_id = ray.get_runtime_context().get_node_id()
    except ImportError:
        pass
    return {"node_id": node_id, "cpu_model": cpu_model(), "cpus": os.cpu_count()}


def tether_commit() -> dict[str, Any]:
    """The git commit of the tether source this process imports (None when it is not a git checkout) and
    whether the checkout had uncommitted changes."""
    src = Path(__file__).resolve().parent.parent

    def git(*argv: str) -> str | None:
        try:
            out = subprocess.run(["git", "-C", str(src), *argv], capture_output=True, text=True, timeout=10,
                                 check=True)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip()

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no") if commit else None
    from tether.tools import __version__

    return {"version": __version__, "commit": commit, "dirty": bool(status) if status is not None else None}


def ray_map(fn: Any, items: list[Any], *, address: str | None, workers: int | None, num_cpus: int = 1,
            what: str = "--ray") -> list[Any]:
    """``[fn(x) for x in items]`` as Ray tasks of ``num_cpus`` CPUs each, results in the order of ``items``.

    A local instance gets ``workers * num_cpus`` CPUs (default: all this machine's). An exception raised by
    ``fn`` is raised here as itself (a TetherError stays one, and exits 2 as it would serially)."""
    local_cpus = (workers or max(1, (os.cpu_count() or 1) // num_cpus)) * num_cpus
    with ray_session(address, local_cpus if address is None else None, what=what) as ray:
        task = ray.remote(num_cpus=num_cpus, max_retries=0)(fn)
        refs = [task.remote(x) for x in items]
        try:
            return ray.get(refs)
        except ray.exceptions.RayTaskError as exc:
            cause = getattr(exc, "cause", None)
            if isinstance(cause, BaseException):
                raise cause from None
            raise
