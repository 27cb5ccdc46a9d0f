"""Session-wide test settings (at the repository root, so that the packages, not tests/<pkg>/, are on sys.path).

JAX's persistent compilation cache is pointed at one folder per test session, so a program that
two tests (or a test and a Ray worker process it starts) compile identically is compiled once.
Results do not change; only the repeated XLA compilation of the Brax/PPO programs is saved.
"""

import os
import tempfile

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="hjbtk-jax-cache-"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
