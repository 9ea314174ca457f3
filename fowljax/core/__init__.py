"""The JAX core: pure array functions (jit, vmap, grad); no host libraries, no files."""
