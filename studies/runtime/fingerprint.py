"""Problem fingerprints (issue 30): what a results folder's problems *are*, not only what they are called.

A study's ``config.json`` names its problems (``ou1d``, ``mut.py:make``). A user's file can change
between an interrupted run and its resume; cells computed before and after would then be tables of
two problems. :func:`fingerprint` records, for one problem name:

- ``source``: the SHA-256 of the factory's source — the file of a ``file.py:function`` reference,
  the module file of a ``package.module:function`` one; ``"built-in"`` for a registered name (the
  toolkit's own code: its coefficients below say whether it changed);
- ``coefficients``: the SHA-256 of the problem's domain and of μ̄(s), D(s), ρ̄(s) at
  :data:`PROBE_FRACTIONS` of the box (rounded to :data:`DIGITS` significant digits, so that the
  last bits of a float64 evaluation do not count) and its γ (the discount rate).

:func:`changes` compares two records and says what changed (source, coefficients or both), which
:func:`studies.runtime.outdir.check` turns into a refusal.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
from pathlib import Path

import numpy as np

PROBE_FRACTIONS = ((0.5,), (0.25, 0.75), (0.8, 0.3, 0.6), (0.1, 0.9))
"""Probe points as fractions of each axis of the box (cycled over the axes: a point of (0.25, 0.75)
in 3-D is (0.25, 0.75, 0.25)); fixed, so that two runs probe the same states."""

DIGITS = 10
"""Significant digits of the probed coefficients that enter the hash."""

KEY = "problem_fingerprints"
"""The key of config.json that holds ``{problem name: fingerprint}``."""


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


def source_file(name: str) -> Path | None:
    """The file that defines a problem reference (None for a registered name or a module without one)."""
    from hjb_toolkit import problems

    if not problems.is_reference(name):
        return None
    where = name.rpartition(":")[0]
    if where.endswith(".py") or "/" in where or "\\" in where:
        return Path(where).expanduser().resolve()
    try:
        found = importlib.util.find_spec(where)
    except (ImportError, ValueError):
        return None
    return Path(found.origin) if found is not None and found.origin and found.origin != "built-in" else None


def probe_points(lower, upper) -> np.ndarray:
    """The probe states of a box: :data:`PROBE_FRACTIONS`, cycled over its axes."""
    lo, hi = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
    n = lo.shape[0]
    frac = np.array([[f[i % len(f)] for i in range(n)] for f in PROBE_FRACTIONS])
    return lo + frac * (hi - lo)


def _rounded(x) -> list:
    a = np.asarray(x, np.float64).reshape(-1)
    return [float(f"{v:.{DIGITS}g}") if np.isfinite(v) else str(v) for v in a]


def coefficients(problem) -> dict:
    """The problem's box and μ̄, D, ρ̄ at the probe points and γ, rounded (module docstring)."""
    import jax

    box = problem.domain
    with jax.enable_x64(True):
        pts = probe_points(box.lower, box.upper)
        import jax.numpy as jnp

        probes = [{"s": _rounded(s), "drift": _rounded(problem.drift(jnp.asarray(s))),
                   "diffusion": _rounded(problem.diffusion(jnp.asarray(s))),
                   "reward_rate": _rounded(problem.reward_rate(jnp.asarray(s)))} for s in pts]
    return {"lower": _rounded(box.lower), "upper": _rounded(box.upper), "discount_rate": _rounded(problem.discount_rate),
            "probes": probes}


def fingerprint(name: str) -> dict:
    """``{"source": ..., "coefficients": ...}`` of the problem ``name`` (module docstring)."""
    from hjb_toolkit import highdim, problems

    if name in highdim.FAMILIES or problems.is_family(name):
        # a family of the package (lq:d=D, sepwell:d=D): its members are fixed by the code and by d and
        # the seed, which the settings record; building one at every probe would cost O(d^3) per point
        return {"source": "built-in family", "coefficients": "determined by the name"}
    path = source_file(name)
    if path is not None:
        try:
            source = _sha(path.read_bytes())
        except OSError as e:
            raise ValueError(f"problem reference {name!r}: cannot read {str(path)!r} ({e.strerror})") from None
    else:
        source = "built-in" if not problems.is_reference(name) else "no source file"
    coeffs = coefficients(problems.get(name))
    return {"source": source, "coefficients": _sha(json.dumps(coeffs, sort_keys=True).encode())}


PROBLEM_KEYS = ("problem", "problems", "network_problems")
"""Settings keys (at any depth of a settings dict) whose values name problems."""


def problem_names(settings) -> list[str]:
    """The problem names in ``settings`` (a study's or command's config): the values of
    :data:`PROBLEM_KEYS` at any depth, and the problem of an ``env`` ``"sde:NAME..."``."""
    found: dict[str, None] = {}

    def walk(obj, key=None):
        if isinstance(obj, dict):
            for k, v in obj.items():
                walk(v, k)
        elif isinstance(obj, (list, tuple)):
            for v in obj:
                walk(v, key)
        elif isinstance(obj, str):
            if key in PROBLEM_KEYS and obj:
                found[obj] = None
            elif key == "env" and obj.startswith("sde:"):
                from rl import sde_env

                found[sde_env.parse_name(obj)[0]] = None

    walk(settings)
    return list(found)


def fingerprints(settings) -> dict:
    """``{problem name: fingerprint}`` of every problem :func:`problem_names` finds."""
    return {name: fingerprint(name) for name in problem_names(settings)}


def changes(old: dict, new: dict) -> list[str]:
    """``"<name>: its source (file) and coefficients changed"``-style lines for every problem in both
    records whose fingerprint differs (a name in only one is not compared: the settings differ then)."""
    out = []
    for name in new:
        if name not in old or not isinstance(old[name], dict):
            continue
        what = [part for part in ("source", "coefficients") if old[name].get(part) != new[name].get(part)]
        if what:
            label = {"source": "its source file" if source_file(name) is not None else "its source",
                     "coefficients": "its coefficients (μ̄, D, ρ̄, γ at the probe points)"}
            out.append(f"problem {name!r}: {' and '.join(label[w] for w in what)} changed")
    return out


__all__ = ["DIGITS", "KEY", "PROBE_FRACTIONS", "changes", "coefficients", "fingerprint", "fingerprints",
           "probe_points", "problem_names", "source_file"]
