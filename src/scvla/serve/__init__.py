"""Serving a trained policy to a robot (`scvla serve`): an openpi-compatible websocket server and its client.

codec     msgpack frames with numpy arrays as openpi's `msgpack_numpy` encodes them; never pickle
protocol  what goes over the wire: the metadata frame, observation checks, control messages, replies
sessions  a checkpoint loaded once, one policy state per connection (the residual policy is stateful)
server    the asyncio server: inference in a bounded thread pool, connection limit, API key, /healthz
client    `RemotePolicy`: a `Policy` the evaluation harness drives exactly like a local one
"""
