"""The robot-side client of ``robobert serve``, importable with only numpy, msgpack and websockets.

    from robobert.client import PolicyClient, ChunkedController
    with PolicyClient("ws://127.0.0.1:8765", token="...", instruction="open the drawer") as client:
        controller = ChunkedController(client)
        while True:
            controller.observe({"rgb_static": img, "rgb_gripper": wrist}, t=time.monotonic())
            robot.apply(controller.action())

See ``robobert.serve.client`` for the details and ``robobert.serve.protocol`` for the wire format.
"""

from robobert.serve.client import Chunk, ChunkedController, PolicyClient, ServerError
from robobert.serve.protocol import PROTOCOL_VERSION, ProtocolError, decode, encode

__all__ = ["Chunk", "ChunkedController", "PolicyClient", "ServerError", "PROTOCOL_VERSION", "ProtocolError",
           "decode", "encode"]
