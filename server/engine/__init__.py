"""The model calls: the engine, its adapter forms and pool builds, step graphs, the patch embedding, the naive baseline."""
