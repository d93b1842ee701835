"""facejax: a differentiable, jit-compiled JAX simulator of the human face and neck."""

__version__ = "0.1.0"
