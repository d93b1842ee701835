"""XLA:CPU flags every facejax entry point sets before jax is imported (no jax import here).

Measured with jax 0.10.2: the CPU fusion emitters can make compiles of deep kinematic chains
grow exponentially (MJX's 8-body neck never returned), and the concurrency-optimised scheduler
deadlocked a vmap over 64 environments. Both are turned off unless the user set them.
"""

import os

CPU_FLAGS = (
    "--xla_cpu_use_fusion_emitters=false",
    "--xla_cpu_enable_concurrency_optimized_scheduler=false",
)


def set_xla_cpu_flags() -> None:
    """Append :data:`CPU_FLAGS` to ``XLA_FLAGS``, keeping any value the user already chose."""
    flags = os.environ.get("XLA_FLAGS", "")
    for flag in CPU_FLAGS:
        if flag.split("=")[0] not in flags:
            flags += " " + flag
    os.environ["XLA_FLAGS"] = flags.strip()
