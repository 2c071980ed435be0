"""The torch-free client side of tail-serve: `server.protocol` (the wire schema), `server.client`
(`PolicyClient`) and `server.zenoh_config`, the same files as the TAIL repository's `server/`."""
