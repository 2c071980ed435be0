"""tail-serve: the frozen base and its hot-swapped adapters over Zenoh (wire schema in tail_client.protocol)."""
