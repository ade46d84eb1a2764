"""The Nomad 200 serial protocol (sans-IO codec) and its pyserial transport.

:mod:`~drivers.nomad200.protocol` is the codec (bytes in, packets and typed errors
out), :class:`Nomad200Driver` the robot behind the driver interface, and
:mod:`~sim.virtual_nomad200` the robot's side answered from the twin.
"""

from drivers.nomad200.protocol import ProtocolError, ReplyTimeout
from drivers.nomad200.serial import LinkDownError, Nomad200Driver, RobotConfigError

__all__ = [
    "LinkDownError",
    "Nomad200Driver",
    "ProtocolError",
    "ReplyTimeout",
    "RobotConfigError",
]
