"""The adapter store: the watched folder, reading and checking adapter files, the loader, residency."""
