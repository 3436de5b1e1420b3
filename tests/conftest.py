import jax

# float64 everywhere (the package also enables it on import); strict rank promotion
# catches silent broadcasting bugs.
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
