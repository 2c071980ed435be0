"""Camera images for LIBERO scenes from simplified render meshes (`fast_render`, used by
`TaskEnv(fast_render=True)`) and the mesh decimation behind them."""
