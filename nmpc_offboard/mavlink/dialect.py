"""The MAVLink 2 ``common`` dialect of pymavlink, imported the one way this project does.

``MAVLINK20=1`` must be set before pymavlink's dialect is imported (it picks the wire version
from the environment); importing it from here guarantees that, and nothing else reaches for
pymavlink's process-wide ``mavutil`` state.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2

MAVLink = mavlink2.MAVLink
MAVLinkMessage = mavlink2.MAVLink_message

__all__ = ["MAVLink", "MAVLinkMessage", "mavlink2"]
