"""The OPC UA server beside REST: DI-shaped actuator objects over a ServicePort.

Optional (``[opcua] enabled``); it runs in ``standstill web``, never in the real-time
engine's process. :mod:`.space` is the address space, :mod:`.security` the policies and
users, :mod:`.server` the server and its thread.
"""

from .server import OpcUaServer, refusal_status

__all__ = ["OpcUaServer", "refusal_status"]
