"""The Nomad 200 serial protocol: a sans-IO codec and session, and their pyserial shell.

:mod:`~drivers.nomad200.protocol` is the codec (bytes in, packets and typed errors
out), :class:`Nomad200Session` the conversation's rules (what to send and send again,
when to reconnect, what a bumper contact forbids) with the time passed in,
:class:`Nomad200Driver` the robot on a serial port behind the driver interface, and
:mod:`~sim.virtual_nomad200` the robot's side answered from the twin.
"""

from drivers.nomad200.protocol import ProtocolError, ReplyTimeout
from drivers.nomad200.serial import Nomad200Driver
from drivers.nomad200.session import LinkDownError, Nomad200Session, RobotConfigError

__all__ = [
    "LinkDownError",
    "Nomad200Driver",
    "Nomad200Session",
    "ProtocolError",
    "ReplyTimeout",
    "RobotConfigError",
]
