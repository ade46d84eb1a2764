"""``--foxglove [HOST:PORT]`` and ``--mcap FILE``: one set of flags for ``run``, ``train``
and ``evaluate``, checked before any work.

The live view has no login: anyone who reaches its port sees the robot. It listens on
the loopback interface unless another host is given together with
``--foxglove-remote``.
"""

from __future__ import annotations

import argparse
import ipaddress
from pathlib import Path

from controller.cli import arguments
from controller.observe.session import Address, ObserveSession
from drivers.errors import NomadLearnError
from sim.maps import MapSpec

DEFAULT_ADDRESS = Address("127.0.0.1", 8765)


class ObserveFlagError(NomadLearnError):
    """A live-view address that may not be served."""


def address(text: str) -> Address:
    """``HOST:PORT`` (``[::1]:PORT`` for an IPv6 host), a port from 0 (any free one) to 65535."""
    host, sep, port_text = text.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not sep or not host or not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(
            f"expected HOST:PORT with a port from 0 to 65535, e.g. {DEFAULT_ADDRESS}, got {text!r}"
        )
    return Address(host, port)


def is_loopback(host: str) -> bool:
    """The host is this machine's loopback interface (by address, or ``localhost``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: where it points is not known before it is bound


def add_observe_flags(parser: argparse.ArgumentParser) -> None:
    """Add the live view and recording flags to ``parser``."""
    parser.add_argument(
        "--foxglove",
        nargs="?",
        const=DEFAULT_ADDRESS,
        default=None,
        type=address,
        metavar="HOST:PORT",
        help=f"serve a live Foxglove view of every tick (default address {DEFAULT_ADDRESS})",
    )
    parser.add_argument(
        "--foxglove-remote",
        action="store_true",
        help="let --foxglove listen on a host other than loopback (the view has no login)",
    )
    parser.add_argument(
        "--mcap",
        default=None,
        metavar="FILE",
        help="record every tick's channels to an MCAP file (replaced if it exists)",
    )


def check_observe_args(args: argparse.Namespace) -> None:
    """Refuse a recording that cannot be written or a view that may not be served.

    Raises:
        OutputPathError: ``--mcap`` names a file that cannot be written.
        ObserveFlagError: ``--foxglove`` names a host other than loopback without
            ``--foxglove-remote``.
    """
    if args.mcap is not None:
        arguments.check_output_file(args.mcap, "--mcap")
    served: Address | None = args.foxglove
    if served is not None and not is_loopback(served.host) and not args.foxglove_remote:
        raise ObserveFlagError(
            f"--foxglove {served}: not a loopback address, and the live view has no login; "
            "add --foxglove-remote to serve it there"
        )


def observe_session(
    args: argparse.Namespace,
    map_spec: MapSpec,
    task: str,
    *,
    robot_time: bool,
    ground_truth: bool,
    exit_on_sigterm: bool = True,
) -> ObserveSession | None:
    """The session the flags ask for (None: neither a view nor a recording)."""
    if args.foxglove is None and args.mcap is None:
        return None
    return ObserveSession(
        map_spec,
        task,
        server=args.foxglove,
        mcap=None if args.mcap is None else Path(args.mcap),
        robot_time=robot_time,
        ground_truth=ground_truth,
        exit_on_sigterm=exit_on_sigterm,
    )
