"""posecast_client: an asyncio client of the posecast animation server.

Needs only numpy, websockets, httpx and ``posecast_protocol`` (never the engine)::

    from posecast_client import connect

    client = await connect("http://127.0.0.1:8765")
    await client.subscribe(characters="all")
    async for frame in client.frames():
        frame.rotations      # (N, J, 4) float32 local quaternions x, y, z, w
        frame.fk_positions   # (N, J, 3) world joint positions, computed here
                             # (client.schema.forward_kinematics: posecast_protocol.Schema)
"""

from posecast_protocol.client_messages import Box, Region

from .client import BlockFeedback, Disconnected, Frame, PosecastClient, ServerError, connect

__all__ = [
    "BlockFeedback",
    "Box",
    "Disconnected",
    "Frame",
    "PosecastClient",
    "Region",
    "ServerError",
    "connect",
]
