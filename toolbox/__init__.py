"""General tooling every package uses and that knows nothing of the policy: the command-line
conventions (`command_line`), progress lines (`progress`), the atomic write (`files`), what
the hardware can do (`hardware`), the percentile definition (`percentile`), and checked
safetensors reading and writing (`safetensors_io`). It imports nothing of the project."""
