"""Many runs at once on Dask: safety campaigns (:mod:`.campaign`), design sweeps (:mod:`.sweep`)."""
