"""Model-free policy evaluation (Algorithm 1 of the paper, appendix B): learn V^π from simulated
transitions with a critic loss (TD, naive-dTD, dTD, β-mixtures) and an MLP value network.

Procedure (one seed):

1. Collect. ``n_paths`` Euler–Maruyama paths of ``n_steps`` steps of size Δt under the fixed policy
   (``hjb_toolkit.simulate``), started uniformly in the box; the buffer is every transition
   (s, r = ρΔt, s′). The buffer is collected once, then trained on (the paper's outer loop with
   one iteration: the policy is fixed, so re-collecting would only add data).
2. Train. ``n_updates`` Adam steps on minibatches of ``batch_size`` transitions drawn uniformly
   with replacement. The target is the current network under ``stop_gradient`` (no target
   network): V̄ = V_θ with θ held fixed inside each step, i.e. a semi-gradient.
3. Return V_θ as a NumPy callable (m, n) → (m,) float64 and the loss history.

Normalisation (so that one learning rate serves every Δt):

- State: the network sees (s − centre)/half-width of the box (a fixed affine map; derivatives
  are with respect to the raw state, rl.networks).
- Value: V = scale·MLP, with scale = RMS(r/Δt)/γ from the collected rewards (V ≈ ρ/γ in size).
- Loss: the losses of rl.losses are in the paper's discrete units (§6.1), whose expected
  semi-gradients vanish as Δt → 0: TD's like Δt (E[δ | s] = Δt·γ(TV − V)), naive-dTD's and
  dTD's like Δt² (residual O(Δt) times a prediction gradient O(Δt)). So TD is rescaled by 1/Δt and
  naive-dTD and dTD by 1/Δt²: the expected update is O(1) in Δt (the continuous-time limit).
  β-mixtures keep the paper's weighting — (1 − β)·TD + β·dTD of the discrete-unit losses, as in
  its PPO critic — times one global 1/Δt. (Adam is nearly invariant to a global scale, so for a
  single loss the rescaling mostly documents the units; for a mixture the relative weight is
  the paper's.)

Caveat measured by the studies (studies.value_error): with noise, the dTD prediction
∇V·Δs + ½ΔsᵀHΔs carries the Itô noise ∇V·σΔB = O(√Δt), so its semi-gradient is biased by
∇_θ ½Δt E|σᵀ∇V|² (a Dirichlet energy, O(Δt) against a signal O(Δt²)) — the double-sampling
problem of residual-gradient methods. And dTD's prediction has no V(s) term, so the level of V
(e.g. the last bias) gets no gradient: dTD alone does not identify the constant part of V.

Seeds are vmapped: :func:`fit_values` trains several seeds in one jitted program.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from hjb_toolkit.domain import Box
from hjb_toolkit.problem import FixedPolicyProblem
from hjb_toolkit.simulate import check_dt, make_kernel
from rl import losses as L
from rl.networks import value_network


@dataclass(frozen=True)
class FitConfig:
    """Hyperparameters of :func:`fit_value` (defaults: 1-D problems, ≈ 1 min on 2 CPU cores)."""

    n_paths: int = 1000
    """Paths collected, each started uniformly in the box."""
    n_steps: int = 100
    """Euler–Maruyama steps per path; transitions = n_paths · n_steps."""
    n_updates: int = 6000
    """Adam steps."""
    batch_size: int = 512
    """Transitions per minibatch."""
    learning_rate: float = 3e-3
    """Adam's initial learning rate (cosine-decayed to 5 % of it)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the MLP."""
    activation: str = "tanh"
    """Twice differentiable (the dTD Hessian term vanishes for ReLU)."""
    second_order: bool = True
    """Include ½ΔsᵀHΔs in the dTD terms (False: the ODE variant)."""
    target_state: str = "next"
    """dTD bootstraps from V̄(s′) ("next", the paper) or V̄(s) ("current", the public code)."""
    normalize_loss: bool = True
    """Rescale TD by 1/Δt and (naive-)dTD by 1/Δt² (module docstring)."""
    log_every: int = 200
    """Updates per jitted chunk; one history row per chunk."""

    def __post_init__(self):
        for name in ("n_paths", "n_steps", "n_updates", "batch_size", "log_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"learning_rate must be finite and > 0, got {self.learning_rate!r}")
        if self.target_state not in ("next", "current"):
            raise ValueError(f"target_state must be 'next' or 'current', got {self.target_state!r}")

    @property
    def n_transitions(self) -> int:
        return self.n_paths * self.n_steps


@dataclass
class FitResult:
    """What :func:`fit_value` returns.

    Fields:
      value: callable points (m, n) → (m,) float64 NumPy, the learned V.
      params: the network parameters (float32 pytree); ``scale`` the fixed output scale.
      history: {"step": (K,), "loss": (K,), ...} one row per ``log_every`` updates (NumPy).
      loss, beta, dt, seed, config: what was trained.
      seconds: {"collect", "train", "total"} wall time (for vmapped seeds: shared by all).
    """

    value: Callable[[np.ndarray], np.ndarray]
    params: object
    scale: float
    history: dict
    loss: str
    beta: float | None
    dt: float
    seed: int
    config: FitConfig
    seconds: dict = field(default_factory=dict)


def make_loss(name: str, dt: float, beta: float | None = None, *, normalize: bool = True) -> L.Loss:
    """The named loss of rl.losses, each component rescaled to O(1) in Δt (module docstring)."""
    dt = check_dt(dt)
    L.get(name, beta)  # validates name and beta with the library's messages
    if not normalize:
        return L.get(name, beta)
    if name.startswith("beta-"):
        # The paper's mixture of the discrete-unit losses (as in its PPO critic), then one global
        # 1/Δt: in discrete units TD's signal and dTD's noise-driven part are both O(Δt).
        return L.scaled(L.get(name, beta), 1.0 / dt)
    factor = {"td": 1.0 / dt, "dtd": 1.0 / dt**2, "naive-dtd": 1.0 / dt**2}[name]
    return L.scaled(L.get(name), factor)


def _loss_options(name: str, config: FitConfig) -> dict:
    opts = {}
    if name != "td":
        opts["second_order"] = config.second_order
    if name in ("dtd", "beta-dtd"):
        opts["target_state"] = config.target_state
    return opts


def _check_problem(problem) -> Box:
    if not isinstance(problem, FixedPolicyProblem):
        raise TypeError(f"problem must be a FixedPolicyProblem, got {type(problem).__name__}")
    if not isinstance(problem.domain, Box):
        raise ValueError("fit_value needs a problem on a Box (initial states are uniform in the box); "
                         "for an LQ problem use its registered box version")
    return problem.domain


@dataclass(frozen=True)
class Cell:
    """One training setting of :func:`fit_grid`: Δt, noise level c (D → c²D in the simulator) and
    number of paths (≤ the config's ``n_paths``, which is what is simulated)."""

    dt: float
    noise: float = 1.0
    n_paths: int | None = None


def _make_train(problem: FixedPolicyProblem, loss_name: str, beta, config: FitConfig):
    """A pure ``train(key, dt, noise, n_paths) -> (params, scale, history)``; Δt, noise and n_paths
    are traced, so one compilation serves a whole grid of them (vmapped with the seeds)."""
    box = _check_problem(problem)
    loss_fn = L.get(loss_name, beta)
    opts = _loss_options(loss_name, config)
    power = 2.0 if loss_name in ("dtd", "naive-dtd") else 1.0  # module docstring: loss normalisation
    net = value_network(box.lower, box.upper, hidden=config.hidden, activation=config.activation)
    kernel = make_kernel(problem, config.n_steps)
    n_chunks = -(-config.n_updates // config.log_every)
    total = n_chunks * config.log_every
    schedule = optax.cosine_decay_schedule(config.learning_rate, total, alpha=0.05)
    optimizer = optax.adam(schedule)
    lower = jnp.asarray(box.lower, jnp.float32)
    width = jnp.asarray(box.widths, jnp.float32)
    gamma = problem.discount_rate

    def train(key, dt, noise, n_paths):
        k_init, k_data, k_net, k_batch = jax.random.split(key, 4)
        s0 = lower + width * jax.random.uniform(k_init, (config.n_paths, box.dim), jnp.float32)
        data = kernel(k_data, s0, dt, noise).as_batch()
        data.pop("action")
        # Paths are stored path-major, so the first n_paths·n_steps rows are the first n_paths paths.
        n_data = n_paths * config.n_steps
        used = (jnp.arange(data["reward"].shape[0]) < n_data).astype(jnp.float32)
        discount = jnp.exp(-gamma * dt)
        factor = dt ** (-power) if config.normalize_loss else 1.0
        # V ≈ ρ/γ in size: the RMS reward rate of the data over γ (floored: ρ ≡ 0 is allowed).
        rms = jnp.sqrt(jnp.sum(used * (data["reward"] / dt) ** 2) / jnp.sum(used))
        scale = jnp.maximum(rms / gamma, 1e-3)
        value_fn = lambda p, s: scale * net.apply(p, s)
        params = net.init(k_net)
        opt_state = optimizer.init(params)

        def update(carry, k):
            params, opt_state = carry
            idx = jax.random.randint(k, (config.batch_size,), 0, n_data)
            batch = jax.tree.map(lambda x: x[idx], data)
            (loss, _), grads = jax.value_and_grad(
                lambda p: loss_fn(value_fn, p, batch, discount=discount, **opts), has_aux=True)(params)
            grads = jax.tree.map(lambda g: factor * g, grads)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), factor * loss

        def chunk(carry, k):
            carry, losses = jax.lax.scan(update, carry, jax.random.split(k, config.log_every))
            return carry, jnp.mean(losses)

        (params, _), history = jax.lax.scan(chunk, (params, opt_state), jax.random.split(k_batch, n_chunks))
        return params, scale, history

    return train, net, n_chunks


def _value_callable(net, params, scale) -> Callable[[np.ndarray], np.ndarray]:
    apply = jax.jit(jax.vmap(lambda s: scale * net.apply(params, s)))

    def value(points) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != net.dim:
            raise ValueError(f"points must have shape (m, {net.dim}), got {p.shape}")
        return np.asarray(apply(jnp.asarray(p, jnp.float32)), dtype=np.float64)

    return value


def _resolve(config: FitConfig | None, overrides: dict) -> FitConfig:
    config = FitConfig() if config is None else config
    if overrides:
        valid = set(asdict(config))
        bad = sorted(set(overrides) - valid)
        if bad:
            raise TypeError(f"unknown fit option(s) {bad}; valid: {sorted(valid)}")
        config = replace(config, **overrides)
    return config


def fit_grid(problem: FixedPolicyProblem, loss: str, cells: Sequence[Cell], *, beta: float | None = None,
             seeds: Sequence[int] = (0,), config: FitConfig | None = None, **overrides) -> list[list[FitResult]]:
    """Train every (cell, seed) pair in ONE jitted program vmapped over the pairs.

    ``config.n_paths`` paths are simulated for every pair and the first ``cell.n_paths`` of them
    used (default: all). Returns ``results[i][j]`` for cell i and seed j.
    """
    config = _resolve(config, overrides)
    L.get(loss, beta)  # validates the name and β with the library's messages
    cells = list(cells)
    if not cells:
        raise ValueError("cells must contain at least one Cell")
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must contain at least one seed")
    for c in cells:
        check_dt(c.dt)
        if not (math.isfinite(c.noise) and c.noise > 0):
            raise ValueError(f"noise must be finite and > 0, got {c.noise!r}")
        n = config.n_paths if c.n_paths is None else c.n_paths
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= config.n_paths:
            raise ValueError(f"n_paths of a cell must be an integer in [1, config.n_paths={config.n_paths}], got {n!r}")
    train, net, n_chunks = _make_train(problem, loss, beta, config)
    pairs = [(c, s) for c in cells for s in seeds]
    keys = jnp.stack([jax.random.PRNGKey(s) for _, s in pairs])
    dts = jnp.asarray([c.dt for c, _ in pairs], jnp.float32)
    noises = jnp.asarray([c.noise for c, _ in pairs], jnp.float32)
    paths = jnp.asarray([config.n_paths if c.n_paths is None else c.n_paths for c, _ in pairs], jnp.int32)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        # float64 NumPy constants inside the problem's coefficients are truncated to float32 here
        # (training is float32 by design); JAX warns once per constant.
        warnings.filterwarnings("ignore", message="Explicitly requested dtype float64")
        params, scale, history = jax.block_until_ready(jax.jit(jax.vmap(train))(keys, dts, noises, paths))
    seconds = time.perf_counter() - t0
    steps = np.arange(1, n_chunks + 1) * config.log_every
    out: list[list[FitResult]] = [[] for _ in cells]
    for i, (c, seed) in enumerate(pairs):
        p = jax.tree.map(lambda x: x[i], params)
        sc = float(scale[i])
        out[cells.index(c)].append(FitResult(
            value=_value_callable(net, p, sc), params=p, scale=sc,
            history={"step": steps, "loss": np.asarray(history[i], np.float64)}, loss=loss, beta=beta,
            dt=float(c.dt), seed=seed, config=config,
            seconds={"total": seconds, "per_fit": seconds / len(pairs)}))
    return out


def fit_values(problem: FixedPolicyProblem, loss: str, dt: float, *, beta: float | None = None,
               seeds: Sequence[int] = (0,), config: FitConfig | None = None, **overrides) -> list[FitResult]:
    """:func:`fit_value` for several seeds at once (one jitted program vmapped over the seeds)."""
    return fit_grid(problem, loss, [Cell(check_dt(dt))], beta=beta, seeds=seeds, config=config, **overrides)[0]


def fit_value(problem: FixedPolicyProblem, loss: str, dt: float, *, beta: float | None = None, seed: int = 0,
              config: FitConfig | None = None, **overrides) -> FitResult:
    """Learn V^π of ``problem`` from simulated transitions with the critic loss ``loss``.

    Args:
      problem: a FixedPolicyProblem on a Box.
      loss: ``td``, ``naive-dtd``, ``dtd``, ``beta-dtd`` or ``beta-naive-dtd`` (rl.losses.get).
      dt: the time step Δt > 0 of the transitions.
      beta: the dTD weight for the ``beta-*`` losses (required there, None otherwise).
      seed: seed of the data and of the network initialisation.
      config: a :class:`FitConfig`; keyword ``overrides`` replace its fields (e.g. n_updates=...).

    Returns:
      A :class:`FitResult` (``value`` (m, n) → (m,) float64, ``history``).

    References: Algorithm 1 (appendix B); losses per Table 1 with the §6.1 scaling.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be an integer, got {seed!r}")
    return fit_values(problem, loss, dt, beta=beta, seeds=(seed,), config=config, **overrides)[0]


def relative_l2_error(value: Callable, exact: Callable, points: np.ndarray, weights: np.ndarray | None = None) -> float:
    """‖V − V*‖ / ‖V*‖ in L² by quadrature: Σ w (V − V*)² / Σ w V*², on points (m, n)."""
    v = np.asarray(value(points), np.float64)
    e = np.asarray(exact(points), np.float64)
    w = np.ones_like(e) if weights is None else np.asarray(weights, np.float64)
    return float(np.sqrt(np.sum(w * (v - e) ** 2) / np.sum(w * e**2)))


__all__ = ["Cell", "FitConfig", "FitResult", "fit_grid", "fit_value", "fit_values", "make_loss", "relative_l2_error"]
