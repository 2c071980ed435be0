"""Turning queued act queries into batches: the batcher, arrivals, the wait room, failure isolation."""
