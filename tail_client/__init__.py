"""tail-client: the robot side of tail-serve, with numpy and eclipse-zenoh as its only
dependencies (no torch, MuJoCo or LIBERO).

`tail_client.protocol` is the wire schema, `tail_client.client` the client (`PolicyClient`,
one request at a time; `PolicySession`, a robot's episodes with retries, session replay and
an adapter fallback), `tail_client.zenoh_config` the Zenoh session settings and
`tail_client.context` the context window the server keeps per session. `tail-serve` and
`tail-sim` import these same modules; `pip install ./tail_client` installs them alone.
"""
