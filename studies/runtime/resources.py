"""Resource guards: estimate what a request costs before allocating, refuse what cannot fit.

Every guard compares an estimate of the peak memory of a request with the memory the machine has
free now (``MemAvailable`` of /proc/meminfo, times :data:`HEADROOM`), and refuses one that does
not fit with one line naming the parameter, the limit and the largest value that fits
(:class:`ResourceError`, a ValueError: exit status 2 on the command line). The bounds are found
by bisection on the same estimate, so a flag's upper bound and the refusal agree.

Estimates (bytes), with N the unknowns of a tensor mesh with c cells per axis in n dimensions:

* FEM of order p: N = (p·c + 1)ⁿ; finite differences: N = (c + 1)ⁿ.
* ``solve`` (assembly and one linear solve): N·b, b by dimension and solver
  (:data:`BYTES_PER_DOF`); a sparse direct solve in 3-D fills in as N^{2/3} more per unknown.
* ``rates`` (assembly with the mass matrix, two sparse LU factorisations — shift-invert
  eigenvalues and the SDIRK integrator —, eight trajectories): twice a direct solve.
* ``expected`` (linear features, P of them; R quadrature rows): the dense P×P matrices A, G and
  their eigen/singular decompositions, about 12·P² doubles, plus one chunk of per-row gradients,
  (1 + n + n²)·max(4·10⁶, P²) doubles (the chunk holds ≈ 4·10⁶/P² rows but at least one). Time:
  R·P²·(1 + n + n²) multiply-adds at :data:`EXPECTED_RATE`.
* ``train`` (PPO, seeds vmapped): seeds·(parameters and Adam state + num_envs·(env state +
  num_steps·transition)) in float32, with a factor :data:`TRAIN_OVERHEAD` for XLA's temporaries.
  This one is a bound from the sizes, not calibrated: it only has to catch requests that are off by
  orders of magnitude (``--seeds 100000`` × 64 envs of hopper: 7 TB).

Calibration (December 2026, a 2-core x86 machine, peak RSS by ``getrusage`` above the RSS after
imports and a warm-up solve, ≈ 340 MB): ``solve`` P1 1-D 200k unknowns 0.81 kB/unknown, P2 1-D
800k 0.74; 2-D direct P1 66k 3.58, 145k 3.57, P2 145k 4.35; 2-D AMG 66k 1.80, 361k 1.59; 3-D
direct P1 9.3k 15.3, 24k 29.4 (∝ N^0.68); 3-D AMG 36k 6.4, P2 16k 7.3; FD 2-D 91k 2.47, 3-D 16k
1.20. The constants below are the largest measured value of each regime times 1.25. ``rates``:
lq2d P1 16.6k unknowns peaked 98 MB above the 374 MB of a 9-unknown run (5.9 kB/unknown, below
twice the direct solve's 5.5). ``expected`` (analyse only, TD, Δt = 0.1, 1000 states × 4³
nodes = 64 000 rows, lq3d): degree 2, 4, 6, 8, 10 (P = 10, 35, 84, 165, 286) took 7.3, 13.0, 22.8,
59.3, 97.5 s — R·P²·13 multiply-adds at 2.6·10⁸/s at degree 6 (compilation included), 3.8·10⁸ at
8, 7·10⁸ at 10; peak RSS rose 180 MB from degree 2 to 10, against an estimate of 424 MB for
degree 10. (Under a load of 10–13 on 2 cores: the rates are lower bounds.) So ``expected lq3d
--degree 40`` (P = 12 341) is estimated at 30 GB and 7 days.

* the analyser's quadrature rows (``study value-error --predicted-points``, ``expected``):
  rl.expected.build_rows holds R = m·(q^n)^k rows (m states, q Gauss–Hermite nodes per axis, k = 2
  increments for iv-dTD/ds-dTD) at once, in float64, copied once more when padded into chunks
  (:func:`analyser_row_doubles`), times :data:`ANALYSER_OVERHEAD`. Calibration (December 2026, the
  same machine, peak RSS above a warm-up analysis of 10 states, degree 2,
  /tmp-style script as in tests/studies/test_hostile_studies.py): ou1d iv-dTD 20 000 states (2.0·10⁶
  rows) rose 357 MB (row doubles 352 MB: ×1.01); lq2d TD 20 000 (7.2·10⁵ rows) 172 MB (132: ×1.30);
  lq2d iv-dTD 1000 (1.3·10⁶ rows) 410 MB (321: ×1.28). With the factor 1.5 and the chunk term of
  ``expected`` the estimates are 1.7–2.5× the measured rises. The issue's command (a 2-D problem,
  iv-dTD, 100 000 states: 1.3·10⁸ rows) is estimated at 48 GB; it was killed at 23.3 GB.
* fits (``study value-error``, rl.evaluation.fit_grid): seeds × settings × transitions in float32
  (:func:`transitions_bytes`), and evaluation grids of points^n (:func:`grid_bytes`): bounds from the
  sizes (not calibrated), for requests off by orders of magnitude.
"""

from __future__ import annotations

import math
from math import comb
from typing import Callable

from hjb_toolkit.checks import available_memory

HEADROOM = 0.8
"""Fraction of MemAvailable a request may take (the rest: the OS, other processes, estimate error)."""

BYTES_PER_DOF = {(1, "direct"): 1.0e3, (1, "amg"): 1.0e3,
                 (2, "direct"): 5.5e3, (2, "amg"): 2.3e3,
                 (3, "direct"): 19.0e3, (3, "amg"): 9.1e3}
"""Peak bytes per unknown of ``solve`` by (dimension, solver); see the module's calibration."""

DIRECT_3D_REFERENCE = 9261
"""Unknowns of the 3-D direct measurement that ``BYTES_PER_DOF[3, "direct"]`` holds; above it the
fill-in adds a factor (N / 9261)^{2/3} (measured exponent 0.68)."""

EXPECTED_RATE = 2.0e8
"""Multiply-adds per second of the expected-dynamics analyser (below the slowest measured rate,
2.6·10⁸/s, so that the time estimate errs long)."""

TRAIN_OVERHEAD = 4.0
"""XLA temporaries of a PPO chunk (rollout, GAE, minibatch gradients, the dTD Hessian-vector
products) relative to the stored rollout and states."""

ENV_STATE_BYTES = {"sde": 256, "brax": 64 * 1024}
"""Bytes of one environment's state: a registry SDE (a few floats) or a Brax physics state
(generalized pipeline of hopper..humanoid: positions, velocities, contacts, mass matrices;
64 kB bounds it)."""


class ResourceError(ValueError):
    """A request that does not fit the machine: one line naming the parameter and the limit."""


def available_bytes() -> int:
    """MemAvailable of /proc/meminfo in bytes (the memory the kernel can give without swapping);
    ``HJBTK_MEMORY_LIMIT`` (bytes, e.g. ``4e9``) overrides it (a container's limit, or a test). The one
    reading of free memory is :func:`hjb_toolkit.checks.available_memory`."""
    return available_memory()


def budget() -> float:
    """The bytes a request may take: :data:`HEADROOM` of :func:`available_bytes`."""
    return HEADROOM * available_bytes()


def fmt_bytes(b: float) -> str:
    for unit, size in (("PB", 1e15), ("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if b >= size:
            return f"{b / size:.3g} {unit}"
    return f"{b / 1e3:.3g} kB"


def fmt_seconds(s: float) -> str:
    if s >= 86400:
        return f"{s / 86400:.3g} days"
    if s >= 3600:
        return f"{s / 3600:.3g} h"
    return f"{s / 60:.3g} min" if s >= 60 else f"{s:.2g} s"


def largest(fits: Callable[[int], bool], lo: int = 1, hi: int = 2 ** 62) -> int:
    """The largest integer x in [lo, hi] with ``fits(x)`` for a monotone ``fits`` (lo − 1 if none)."""
    if not fits(lo):
        return lo - 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if fits(mid):
            lo = mid
        else:
            hi = mid - 1
    return lo


# --- meshes --------------------------------------------------------------------------------------


def mesh_dofs(cells: int, dim: int, order: int = 1) -> int:
    """Unknowns of a tensor mesh with ``cells`` per axis: (order·cells + 1)^dim (FD: order 1)."""
    return (order * int(cells) + 1) ** int(dim)


def _solver_for(dofs: int, dim: int, solver: str) -> str:
    if solver in ("direct", "amg"):
        return solver
    from pde_solvers.fem import DIRECT_MAX_DOFS

    return "direct" if dofs <= DIRECT_MAX_DOFS[min(int(dim), 3)] else "amg"  # any d: 3-D's rule above


def solve_bytes(dofs: int, dim: int, solver: str = "auto") -> float:
    """Peak bytes of assembling and solving a system with ``dofs`` unknowns (module docstring)."""
    kind = _solver_for(dofs, dim, solver)
    b = BYTES_PER_DOF[min(dim, 3), kind] * dofs
    if dim >= 3 and kind == "direct":
        b *= max(1.0, dofs / DIRECT_3D_REFERENCE) ** (2.0 / 3.0)
    return b


def rates_bytes(dofs: int, dim: int) -> float:
    """Peak bytes of ``hjbtk rates`` on ``dofs`` unknowns: two direct factorisations' worth."""
    return 2.0 * solve_bytes(dofs, dim, "direct")


def check_mesh(cells: int, dim: int, order: int = 1, *, what: str = "solve", solver: str = "auto",
               flag: str = "--cells") -> int:
    """Refuse a mesh whose ``what`` ("solve" or "rates") would not fit in memory; return its unknowns.

    Raises:
      ResourceError: naming ``flag``, the estimate, the limit and the largest cells per axis that fit.
    """
    cost = (lambda c: rates_bytes(mesh_dofs(c, dim, order), dim)) if what == "rates" else \
        (lambda c: solve_bytes(mesh_dofs(c, dim, order), dim, solver))
    limit = budget()
    need = cost(cells)
    if need > limit:
        best = largest(lambda c: cost(c) <= limit)
        dofs = mesh_dofs(cells, dim, order)
        raise ResourceError(
            f"{flag} {cells} is too large: {dim}-D order {order} gives {dofs:.3g} unknowns, about "
            f"{fmt_bytes(need)} of memory, over the limit {fmt_bytes(limit)} ({HEADROOM:.0%} of the "
            f"{fmt_bytes(available_bytes())} available); the largest {flag} that fits is {best}")
    return mesh_dofs(cells, dim, order)


# --- linear features (rl.expected) ------------------------------------------------------------


def polynomial_count(dim: int, degree: int) -> int:
    """Monomials of total degree ≤ degree in dim variables: C(dim + degree, degree)."""
    return comb(int(dim) + int(degree), int(degree))


def expected_cost(features: int, rows: int, dim: int) -> tuple[float, float]:
    """(peak bytes, seconds) of the expected-dynamics analysis with P features and R rows."""
    p = float(features)
    per_row = 1.0 + dim + dim * dim
    memory = 8.0 * (12.0 * p * p + per_row * max(4.0e6, p * p))
    seconds = rows * p * p * per_row / EXPECTED_RATE
    return memory, seconds


def check_features(features: int, rows: int, dim: int, *, flag: str, value: int,
                   count: Callable[[int], int], max_seconds: float | None = None) -> tuple[float, float]:
    """Refuse an analysis with ``features`` features that would not fit in memory (or exceed
    ``max_seconds``); ``count(v)`` gives the features of flag value v, for the largest that fits.

    Returns the (bytes, seconds) estimate.
    """
    memory, seconds = expected_cost(features, rows, dim)
    limit = budget()

    def fits(v: int) -> bool:
        m, s = expected_cost(count(v), rows, dim)
        return m <= limit and (max_seconds is None or s <= max_seconds)

    too_big = memory > limit
    too_long = max_seconds is not None and seconds > max_seconds
    if too_big or too_long:
        best = largest(fits, 1, max(1, value))
        why = (f"about {fmt_bytes(memory)} of memory, over the limit {fmt_bytes(limit)} ({HEADROOM:.0%} of the "
               f"{fmt_bytes(available_bytes())} available)") if too_big else \
              (f"an estimated {fmt_seconds(seconds)}, over --max-minutes {max_seconds / 60:g}")
        raise ResourceError(f"{flag} {value} gives {features} features and {rows} quadrature rows: {why}; "
                            f"the largest {flag} that fits is {best}")
    return memory, seconds


# --- the analyser's quadrature rows (rl.expected.build_rows) ------------------------------------


ANALYSER_NODES = {1: 10, 2: 6, 3: 4}
"""Gauss–Hermite nodes per axis of rl.expected by dimension (its default; 3 above 3-D)."""

ANALYSER_OVERHEAD = 1.5
"""Peak bytes of building the analyser's rows over the doubles they hold (:func:`analyser_bytes`);
calibrated in the module docstring (measured 1.0–1.3 of the row doubles)."""


def analyser_nodes(dim: int) -> int:
    """Gauss–Hermite nodes per axis of the analyser in ``dim`` dimensions."""
    return ANALYSER_NODES.get(int(dim), 3)


def analyser_increments(needs: str) -> int:
    """Independent increments of one row (rl.expected.increments_per_row): 2 for "previous" and
    "two-successors", else 1."""
    return 2 if needs in ("previous", "two-successors") else 1


def analyser_rows(states: int, dim: int, needs: str) -> int:
    """R = m·(q^n)^k quadrature rows of m states (rl.expected.build_rows)."""
    return int(states) * analyser_nodes(dim) ** (int(dim) * analyser_increments(needs))


def analyser_row_doubles(dim: int, needs: str) -> int:
    """Doubles held per quadrature row at the peak of rl.expected.expected_system: the inputs (the
    repeated state n, its increments k·n, the weight), the batch row (obs, next_obs, reward and four
    marks: 2n + 5; "previous": prev_obs and a mark, n + 1 more; "two-successors": a second
    successor, n + 3 more; "model": the drift and D·Δt, n + n² more) twice — the float64 copy and
    the padded copy of every chunk's rows."""
    n = int(dim)
    k = analyser_increments(needs)
    extra = {"previous": n + 1, "two-successors": n + 3, "model": n + n * n}.get(needs, 0)
    return (n + k * n + 1) + 2 * (2 * n + 5 + extra)


def analyser_bytes(states: int, dim: int, needs: str, features: int) -> float:
    """Peak bytes of one rl.expected analysis on ``states`` states: the rows (:func:`analyser_rows`
    × :func:`analyser_row_doubles` doubles × :data:`ANALYSER_OVERHEAD`) plus the dense matrices and
    one chunk's gradients (:func:`expected_cost`)."""
    rows = analyser_rows(states, dim, needs)
    return ANALYSER_OVERHEAD * 8.0 * rows * analyser_row_doubles(dim, needs) + \
        expected_cost(features, rows, dim)[0]


def check_analyser(states: int, dim: int, needs: str, features: int, *, flag: str = "--predicted-points",
                   what: str = "") -> float:
    """Refuse an analysis on ``states`` states that would not fit in memory, naming ``flag`` and the
    largest number of states that fits; returns the estimate (bytes)."""
    limit = budget()
    need = analyser_bytes(states, dim, needs, features)
    if need <= limit:
        return need
    best = largest(lambda m: analyser_bytes(m, dim, needs, features) <= limit, 1, max(1, int(states)))
    run = f" ({what})" if what else ""
    q, k = analyser_nodes(dim), analyser_increments(needs)
    raise ResourceError(f"{flag} {states} is too large{run}: {states} states x {q}^{dim * k} quadrature nodes = "
                        f"{analyser_rows(states, dim, needs):.3g} rows need about {fmt_bytes(need)} of memory, over "
                        f"the limit {fmt_bytes(limit)} ({HEADROOM:.0%} of the {fmt_bytes(available_bytes())} "
                        f"available); the largest {flag} that fits is {best}" +
                        ("" if best >= 1 else " (none: turn the prediction off, --no-predict)"))


# --- simulated transitions and evaluation grids -----------------------------------------------------


TRANSITION_OVERHEAD = 2.0
"""Peak bytes of a vmapped fit (rl.evaluation.fit_grid) over its stored transitions in float32 (the
simulation's output and one copy); not calibrated: a bound that catches requests off by orders of
magnitude (the value-error default, 5 seeds × ≤ 18 settings × 3000 × 100 transitions, is 1.7 GB)."""


def transitions_bytes(transitions: int, dim: int) -> float:
    """Peak bytes of holding ``transitions`` simulated transitions (obs, next_obs, a few scalars:
    2n + 6 float32 each) at :data:`TRANSITION_OVERHEAD`."""
    return TRANSITION_OVERHEAD * 4.0 * float(transitions) * (2 * int(dim) + 6)


def check_count(value: int, cost: Callable[[int], float], *, flag: str, what: str) -> float:
    """Refuse ``flag value`` whose ``cost(value)`` (bytes, monotone in the value) would not fit in
    memory, naming the largest value that fits; ``what`` says what the bytes hold."""
    limit = budget()
    need = cost(int(value))
    if need <= limit:
        return need
    best = largest(lambda v: cost(v) <= limit, 1, max(1, int(value)))
    raise ResourceError(f"{flag} {value} is too large: {what} need about {fmt_bytes(need)} of memory, over the "
                        f"limit {fmt_bytes(limit)} ({HEADROOM:.0%} of the {fmt_bytes(available_bytes())} available); "
                        f"the largest {flag} that fits is {best}")


def grid_bytes(points_per_axis: int, dim: int, copies: int = 1) -> float:
    """Bytes of ``copies`` float64 values (and an n-vector of coordinates) on a tensor grid of
    ``points_per_axis``^dim points, with the gradient: (1 + 2n) doubles per point per copy."""
    return 8.0 * float(points_per_axis) ** int(dim) * (1 + 2 * int(dim)) * max(1, int(copies))


# --- PPO training ---------------------------------------------------------------------------------


def train_bytes(seeds: int, num_envs: int, num_steps: int, obs_size: int, action_size: int,
                hidden: tuple[int, ...], env_kind: str) -> float:
    """Peak bytes of a PPO run with ``seeds`` vmapped seeds (module docstring), float32."""
    widths = [obs_size, *hidden]
    params = 0
    for head_out in (2 * action_size, 1):  # actor (mean, log std) and critic MLPs
        layers = widths + [head_out]
        params += sum(a * b + b for a, b in zip(layers, layers[1:]))
    per_seed_params = 4.0 * 5 * params  # parameters, gradients, two Adam moments, a copy
    transition = 4.0 * (2 * obs_size + 2 * action_size + 8)
    per_env = ENV_STATE_BYTES[env_kind] + num_steps * transition
    return TRAIN_OVERHEAD * seeds * (per_seed_params + num_envs * per_env)


def check_train(seeds: int, num_envs: int, num_steps: int, obs_size: int, action_size: int,
                hidden: tuple[int, ...], env_kind: str, *, envs_flag: bool = True, what: str = "") -> float:
    """Refuse a PPO run that would not fit in memory, naming --seeds or --num-envs (the larger
    share) with the largest value that fits at the other's value; ``envs_flag=False`` (a study,
    which has no --num-envs flag) always names --seeds. ``what`` names the run in the message.
    Returns the estimate."""
    limit = budget()
    need = train_bytes(seeds, num_envs, num_steps, obs_size, action_size, hidden, env_kind)
    if need <= limit:
        return need
    best_seeds = largest(lambda s: train_bytes(s, num_envs, num_steps, obs_size, action_size, hidden,
                                               env_kind) <= limit)
    best_envs = largest(lambda e: train_bytes(seeds, e, num_steps, obs_size, action_size, hidden,
                                              env_kind) <= limit)
    by_seeds = seeds >= num_envs or best_envs < 1 or not envs_flag
    flag, best = ("--seeds", best_seeds) if by_seeds else ("--num-envs", best_envs)
    value = seeds if flag == "--seeds" else num_envs
    other = ("" if not envs_flag else
             f"; or --num-envs {best_envs} at --seeds {seeds}" if flag == "--seeds" and best_envs >= 1 else
             f"; or --seeds {best_seeds} at --num-envs {num_envs}" if flag == "--num-envs" and best_seeds >= 1 else "")
    run = f" ({what})" if what else ""
    raise ResourceError(f"{flag} {value} is too large{run}: {seeds} seeds x {num_envs} envs x {num_steps} steps need about "
                        f"{fmt_bytes(need)} of memory, over the limit {fmt_bytes(limit)} ({HEADROOM:.0%} of the "
                        f"{fmt_bytes(available_bytes())} available); the largest {flag} that fits is {best}{other}")


BRAX_OBS_ACTIONS = (400, 20)
"""Observation and action sizes assumed for a Brax environment by the PPO memory guard (humanoid, the
largest of rl.envs, has 244 and 17), so that it needs no environment built to check."""


def check_ppo(config, *, envs_flag: bool = True, what: str = "") -> float:
    """:func:`check_train` for an `rl.ppo.PPOConfig` (its env's sizes bounded without building it):
    the guard of ``hjbtk train`` and of every PPO study, before anything is built."""
    if config.env.startswith("sde:"):
        from hjb_toolkit import problems
        from rl import sde_env

        dim = problems.spec(sde_env.parse_name(config.env)[0]).dim
        obs, act, kind = dim, dim, "sde"  # at most n actions: a bound
    else:
        (obs, act), kind = BRAX_OBS_ACTIONS, "brax"
    return check_train(config.num_seeds, config.num_envs, config.num_steps, obs, act, tuple(config.hidden_sizes),
                       kind, envs_flag=envs_flag, what=what)


__all__ = ["BRAX_OBS_ACTIONS", "ResourceError", "analyser_bytes", "analyser_rows", "available_bytes", "budget",
           "check_analyser", "check_count", "check_features", "check_mesh", "grid_bytes", "transitions_bytes",
           "check_ppo", "check_train",
           "expected_cost", "largest", "mesh_dofs", "polynomial_count", "rates_bytes", "solve_bytes",
           "train_bytes"]
