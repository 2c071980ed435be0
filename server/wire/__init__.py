"""What the server keeps and answers per client: sessions, per-adapter metrics, the Zenoh router."""
