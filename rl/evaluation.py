"""Model-free policy evaluation (Algorithm 1 of the paper, appendix B): learn V^π from simulated
transitions with any registered critic loss (rl.losses.LOSSES: TD, naive-dTD, dTD, β-mixtures,
the unbiased iv-dTD and ds-dTD, the oracle-dTD diagnostic) and an MLP value network.

Procedure (one seed):

1. Collect. ``n_paths`` Euler–Maruyama paths of ``n_steps`` steps of size Δt under the fixed policy
   (``hjb_toolkit.simulate``), started uniformly in the box; the buffer is every transition
   (s, r = ρΔt, s′). The buffer is collected once, then trained on (the paper's outer loop with
   one iteration: the policy is fixed, so re-collecting would only add data). What else a loss
   needs (``LossSpec.needs``) comes with it: s_{t−1} of the same path ("previous"), a second,
   independent successor of every state ("two-successors": the simulator branches), or the
   model's μ̄Δt and DΔt at s ("model").
2. Train. ``n_updates`` Adam steps on minibatches of ``batch_size`` transitions drawn uniformly
   with replacement. The target is the current network under ``stop_gradient`` (no target
   network): V̄ = V_θ with θ held fixed inside each step, i.e. a semi-gradient.
3. Return V_θ as a NumPy callable (m, n) → (m,) float64 and the loss history.

Normalisation (so that one learning rate serves every Δt):

- State: the network sees (s − centre)/half-width of the box (a fixed affine map; derivatives
  are with respect to the raw state, rl.networks).
- Value: V = scale·MLP, with scale = RMS(r/Δt)/γ from the collected rewards (V ≈ ρ/γ in size).
- Loss: the losses of rl.losses are in the paper's discrete units (§6.1), whose expected
  semi-gradients vanish as Δt → 0: TD's like Δt (E[δ | s] = Δt·γ(TV − V)), the dTD family's like
  Δt² (residual O(Δt) times a prediction gradient O(Δt)). Each is rescaled by 1/Δt^order
  (``rl.losses.dt_order``): the expected update is O(1) in Δt (the continuous-time limit).
  β-mixtures keep the paper's weighting — (1 − β)·TD + β·dTD of the discrete-unit losses, as in
  its PPO critic — times one global 1/Δt. (Adam is nearly invariant to a global scale, so for a
  single loss the rescaling mostly documents the units; for a mixture the relative weight is
  the paper's.)

Caveat measured by the studies (studies.value_error, tests/rl/test_fixed_points.py): with noise,
the dTD prediction ∇V·Δs + ½ΔsᵀHΔs carries the Itô noise ∇V·σΔB = O(√Δt), so its semi-gradient
is biased by ∇_θ ½Δt E|σᵀ∇V|² (a Dirichlet energy, O(Δt) against a signal O(Δt²)) — the
double-sampling problem of residual-gradient methods. And dTD's prediction has no V(s) term, so
the level of V (e.g. the last bias) gets no gradient: dTD alone does not identify the constant
part of V. iv-dTD (lagged instrument) and ds-dTD (double sampling) remove the bias and learn the
level; their gradient's signal-to-noise ratio per sample is O(Δt), so they need more samples as
Δt falls (DESIGN.md §4.1).

Divergence guard: after every chunk of ``log_every`` updates (inside the jitted scan) the fit stops
when the loss or the parameters are non-finite or the fit runs away (:data:`RUNAWAY_FACTOR`,
:data:`VALUE_BOUND_FACTOR`, :data:`SURROGATE_FACTOR`, and for oracle-dTD, whose loss is the squared
HJB residual, :data:`RESIDUAL_RISE`); it then returns the best iterate seen (the smallest chunk mean
of :func:`watched_quantity` after the warm-up) and ``FitResult.diverged``,
``stopped_at``, ``best_chunk`` and a one-line ``message``. A fit that does not diverge returns its
last iterate, as before. Measured case: ``hjbtk evaluate ou1d --loss iv-dtd --dt 0.01`` (iv-dTD's
flow is unstable there, rl.expected) ran to a relative error of 1.93 with its loss at −4.9·10³;
the guard stops it in chunk 24 and keeps chunk 18 (relative error 1.44).

Walls: ``FitConfig.mask_reflected`` passes ``mask_reflected`` to the increment-based losses. It is
off by default: measured (rl.expected, degree 6, ou1d and doublewell1d, Δt = 0.01 and 0.1) it
leaves the rates of naive-dTD, dTD, ds-dTD and the β-mixtures unchanged and makes their fixed
points slightly worse; it makes iv-dTD's flow less unstable but its fixed point worse; networks
(2 seeds) move by less than their seed spread.

Seeds are vmapped: :func:`fit_values` trains several seeds in one jitted program.
"""

from __future__ import annotations

import inspect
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
from hjb_toolkit.simulate import check_dt, check_seed, make_kernel
from rl import losses as L
from rl.networks import value_network


@dataclass(frozen=True)
class FitConfig:
    """Hyperparameters of :func:`fit_value` (defaults: 1-D problems, ≈ 1 min on 2 CPU cores)."""

    n_paths: int = 1000
    """Paths collected, each started uniformly in the box."""
    n_steps: int = 100
    """Euler–Maruyama steps per path; transitions = n_paths · n_steps."""
    substeps: int = 1
    """Euler–Maruyama substeps per recorded step of Δt (hjb_toolkit.simulate.make_kernel): k > 1 makes
    the data close to samples of the continuous process at spacing Δt instead of one Euler step."""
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
    mask_reflected: bool = False
    """Leave the rows whose increments were reflected at a wall out of the increment-based loss
    terms (rl.losses ``mask_reflected``; TD's bootstrap is never masked)."""
    log_every: int = 200
    """Updates per jitted chunk; one history row per chunk."""

    def __post_init__(self):
        for name in ("n_paths", "n_steps", "substeps", "n_updates", "batch_size", "log_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"learning_rate must be finite and > 0, got {self.learning_rate!r}")
        if self.target_state not in L.TARGET_STATES:
            raise ValueError(f"target_state must be one of {list(L.TARGET_STATES)}, got {self.target_state!r}")

    @property
    def n_transitions(self) -> int:
        return self.n_paths * self.n_steps


@dataclass
class FitResult:
    """What :func:`fit_value` returns.

    Fields:
      value: callable points (m, n) → (m,) float64 NumPy, the learned V.
      gradient: callable points (m, n) → (m, n) float64 NumPy, ∇V of the learned V (autodiff).
      states: (K, n) float64, a uniform sample (with replacement) of the states trained on, for
        errors weighted by the training distribution (K = min(4096, transitions used)).
      params: the network parameters (float32 pytree); ``scale`` the fixed output scale.
      history: {"step": (K,), "loss": (K,), ...} one row per ``log_every`` updates (NumPy).
      loss, beta, dt, seed, config: what was trained.
      seconds: {"collect", "train", "total"} wall time (for vmapped seeds: shared by all).
      diverged: the divergence guard stopped the fit (non-finite loss or parameters, or the
        watched loss ran away: :data:`RUNAWAY_FACTOR`); ``params``/``value`` are then the best
        iterate seen (smallest watched chunk mean), not the last.
      stopped_at: the update count at which it stopped (None if it did not).
      best_chunk: the chunk (1-based, ``log_every`` updates each) whose end gave the best iterate.
      message: one line saying what happened (None when the fit did not diverge).
    """

    value: Callable[[np.ndarray], np.ndarray]
    gradient: Callable[[np.ndarray], np.ndarray]
    states: np.ndarray
    params: object
    scale: float
    history: dict
    loss: str
    beta: float | None
    dt: float
    seed: int
    config: FitConfig
    seconds: dict = field(default_factory=dict)
    diverged: bool = False
    stopped_at: int | None = None
    best_chunk: int | None = None
    message: str | None = None


def make_loss(name: str, dt: float, beta: float | None = None, *, normalize: bool = True) -> L.Loss:
    """The named loss of rl.losses, rescaled by 1/Δt^order to O(1) in Δt (module docstring).

    β-mixtures keep the paper's weighting of the discrete-unit losses (as in its PPO critic) and
    get one global 1/Δt: in discrete units TD's signal and dTD's noise-driven part are both O(Δt).
    """
    dt = check_dt(dt)
    loss = L.get(name, beta)  # validates name and beta with the library's messages
    if not normalize:
        return loss
    return L.scaled(loss, dt ** -L.dt_order(name))


def loss_options(loss: L.Loss, config: FitConfig) -> dict:
    """The FitConfig options (second_order, target_state, mask_reflected) that ``loss`` takes (what
    fit_value passes it; ``rl.expected.analyse(options=...)`` takes the same to analyse the same loss)."""
    accepted = inspect.signature(loss).parameters
    opts = {"second_order": config.second_order, "target_state": config.target_state,
            "mask_reflected": config.mask_reflected}
    return {k: v for k, v in opts.items() if k in accepted}


#: What the simulated data of :func:`fit_grid` can give a loss (rl.losses.NEEDS): the simulator
#: keeps s_{t−1} of every path, can branch (a second successor of every state) and knows μ̄ and D.
SIMULATOR_PROVIDES = ("transition", "previous", "two-successors", "model")

_NEEDS_TEXT = {"previous": "the previous state s_{t−1} of the same path",
               "two-successors": "a second, independent successor of the same state (a simulator that can branch)",
               "model": "the model's drift μ̄ and diffusion D"}


def check_needs(loss: str, provides: Sequence[str] = SIMULATOR_PROVIDES, source: str = "the simulator") -> None:
    """Refuse loss ``loss`` with a clear message where the data source cannot give what it needs."""
    need = L.spec(loss).needs
    if need not in provides:
        raise ValueError(f"loss {loss!r} needs {_NEEDS_TEXT.get(need, need)}, which {source} cannot provide "
                         f"(it provides: {', '.join(provides)}); choose another loss, e.g. one of "
                         f"{', '.join(L.loss_names(needs=provides))}")


def _check_problem(problem) -> Box:
    if not isinstance(problem, FixedPolicyProblem):
        raise TypeError(f"problem must be a FixedPolicyProblem, got {type(problem).__name__}")
    if not isinstance(problem.domain, Box):
        raise ValueError("fit_value needs a problem on a Box (initial states are uniform in the box); "
                         "for an LQ problem use its registered box version")
    return problem.domain


_STATE_SAMPLE = 4096  # training states kept per fit for distribution-weighted errors

RUNAWAY_FACTOR = 1e3
"""Runaway test 1 (every loss): a chunk's watched quantity (:func:`watched_quantity`, a mean of
squared errors) above this times its smallest value in the chunks after the warm-up. A converging
loss does not return three orders of magnitude above its best chunk mean (a mean over
``log_every`` updates, so minibatch noise is averaged out); a runaway flow grows it geometrically.
The warm-up chunk is excluded because V ≈ 0 at the start has an artificially small loss (TD's
r²/Δt against its noise floor |σᵀ∇V|², a ratio of order 1/Δt)."""
VALUE_BOUND_FACTOR = 10.0
"""Runaway test 2 (every loss): the RMS of V over the training-state sample above this times
B = max|r|/(1 − γ_d) ≥ ‖ρ̄‖∞/γ, a bound every value of this reward obeys. Then the relative error
is certainly above this factor minus one: V is not a value function of this problem."""
SURROGATE_FACTOR = 10.0
"""Runaway test 3 (iv-dtd, ds-dtd, whose loss is a surrogate that can be negative): |loss| above this
times the data's mean ρ². In fit_value's units their loss is E[δ·z]/Δt² ≈ E[((L − γ)V + ρ̄)·(L̃ − γ)V]
(O(1) in Δt, ≈ 0 at a fixed point, E[ρ̄²] for ds-dtd at V = 0); by Cauchy–Schwarz |loss| > 10·E[ρ²]
needs ‖(γ − L)V − ρ̄‖·‖(γ − L̃)V‖ > 10‖ρ̄‖², i.e. V's HJB residual or its operator image several times
the size of the reward: a flow running off along an unstable mode, as iv-dTD's does on ou1d
(rl.expected: its rate is negative there)."""
RESIDUAL_FACTOR = 4.0
RESIDUAL_RISE = 2.0
"""Runaway test 4 (oracle-dtd, whose loss is the squared HJB residual itself): a chunk's watched mean
above :data:`RESIDUAL_RISE` times its best (after the warm-up) *and* above :data:`RESIDUAL_FACTOR`
times the data's mean ρ², the residual of V ≡ 0. In fit_value's units oracle-dTD's loss is
E[(LV(s) + ρ̄(s) − γV̄(s′))²] = E[((L − γ)V + ρ̄)²] + O(Δt): its prediction carries no Itô noise, so
(unlike TD's and dTD's, whose noise floor |σᵀ∇V|² grows as V is learned, hence test 1's wide
factor) a converging fit's residual only falls to its approximation floor; a chunk mean (over
``log_every`` updates, minibatch noise averaged out) that doubles its best while the fit is
worse than doing nothing (residual RMS twice that of V ≡ 0) is a flow running away. Measured:
``hjbtk evaluate lq2d --loss oracle-dtd --dt 0.01`` ran its loss from 58 up to 632 (×11, not the
10³ of test 1; V stayed inside test 2's bound) and ended with a relative error of 73, centred 62,
``diverged: false``; the issue's case ran from 421 up to 2242."""
RESIDUAL_LOSSES = ("oracle-dtd",)
"""The losses whose watched quantity is the squared HJB residual with no noise floor (test 4)."""
_WARMUP_CHUNKS = 1
"""Chunks before the runaway tests apply and the best iterate is tracked."""
_REASONS = {1: "the loss or the parameters became non-finite",
            2: f"the watched loss exceeded {RUNAWAY_FACTOR:g} times its best",
            3: f"the value's RMS exceeded {VALUE_BOUND_FACTOR:g} times the bound max|r|/(1 − γ_d) of any value",
            4: f"the surrogate loss exceeded {SURROGATE_FACTOR:g} times the mean squared reward rate in size",
            5: f"the squared HJB residual (the loss) rose above {RESIDUAL_RISE:g} times its best and "
               f"{RESIDUAL_FACTOR:g} times that of V ≡ 0 (the mean squared reward rate)"}


@dataclass(frozen=True)
class Cell:
    """One training setting of :func:`fit_grid`: Δt, noise level c (D → c²D in the simulator) and
    number of paths (≤ the config's ``n_paths``, which is what is simulated)."""

    dt: float
    noise: float = 1.0
    n_paths: int | None = None


def _all_finite(tree) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def watched_quantity(loss_name: str, beta: float | None = None) -> Callable[[jax.Array, dict], jax.Array]:
    """``(loss, metrics) -> scalar``: what the divergence guard watches for loss ``loss_name``.

    A mean of squared errors for every loss: the loss itself, except for the surrogates whose
    value is not one (iv-dtd's sg(δ)·z and ds-dtd's δ₁δ₂ can be negative and are ≈ 0 at a fixed
    point), where it is their ``residual_sq`` (mean δ²); for beta-iv-dtd (1 − β)·TD loss + β·that.
    """
    if loss_name in ("iv-dtd", "ds-dtd"):
        return lambda loss, m: m["residual_sq"]
    if loss_name == "beta-iv-dtd":
        b = float(beta)
        return lambda loss, m: (1.0 - b) * m["td/loss"] + b * m["iv_dtd/residual_sq"]
    return lambda loss, m: loss


def _make_train(problem: FixedPolicyProblem, loss_name: str, beta, config: FitConfig):
    """A pure ``train(key, dt, noise, n_paths) -> (params, scale, history, states, guard)``; Δt, noise and
    n_paths are traced, so one compilation serves a whole grid of them (vmapped with the seeds).
    ``guard`` is the divergence guard's report (:data:`RUNAWAY_FACTOR`)."""
    box = _check_problem(problem)
    loss_fn = L.get(loss_name, beta)
    watched = watched_quantity(loss_name, beta)
    opts = loss_options(loss_fn, config)
    power = float(L.dt_order(loss_name))  # module docstring: loss normalisation
    needs = L.spec(loss_name).needs
    net = value_network(box.lower, box.upper, hidden=config.hidden, activation=config.activation)
    kernel = make_kernel(problem, config.n_steps, branch=needs == "two-successors", substeps=config.substeps)
    n_states = min(_STATE_SAMPLE, config.n_transitions)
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
        if needs != "previous":
            data.pop("prev_obs"), data.pop("prev_successor"), data.pop("prev_reflected")
        if needs == "model":  # already times Δt (rl.losses.oracle_dtd); D → noise²·D as in the simulator
            data["drift"] = jax.vmap(problem.drift)(data["obs"]).astype(jnp.float32) * dt
            data["diffusion"] = jax.vmap(problem.diffusion)(data["obs"]).astype(jnp.float32) * (noise**2 * dt)
        # Paths are stored path-major, so the first n_paths·n_steps rows are the first n_paths paths.
        n_data = n_paths * config.n_steps
        states = data["obs"][jax.random.randint(jax.random.fold_in(k_batch, 1), (n_states,), 0, n_data)]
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
            (loss, metrics), grads = jax.value_and_grad(
                lambda p: loss_fn(value_fn, p, batch, discount=discount, **opts), has_aux=True)(params)
            grads = jax.tree.map(lambda g: factor * g, grads)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), (factor * loss, factor * watched(loss, metrics))

        def run_chunk(carry, k):
            carry, (losses, watch) = jax.lax.scan(update, carry, jax.random.split(k, config.log_every))
            return carry, jnp.mean(losses), jnp.mean(watch)

        surrogate = loss_name in ("iv-dtd", "ds-dtd")
        residual = loss_name in RESIDUAL_LOSSES
        # every value of this reward is bounded by max|r|/(1 − γ_d) (≥ ‖ρ̄‖∞/γ)
        bound = jnp.max(used * jnp.abs(data["reward"])) / (1.0 - discount)
        mean_rho2 = jnp.sum(used * (data["reward"] / dt) ** 2) / jnp.sum(used)
        # the residual of V ≡ 0 in the units of the watched loss (Δt^order · ρ² without normalize_loss)
        rho2_watched = mean_rho2 * (1.0 if config.normalize_loss else dt ** power)
        v_states = jax.vmap(value_fn, in_axes=(None, 0))

        def chunk(state, xs):
            k, c = xs
            carry, guard = state
            new_carry, loss_c, watch_c = jax.lax.cond(
                guard["stopped"], lambda: (carry, jnp.float32(jnp.nan), jnp.float32(jnp.nan)), lambda: run_chunk(carry, k))
            v_rms = jnp.sqrt(jnp.mean(v_states(new_carry[0], states) ** 2))
            finite = jnp.isfinite(loss_c) & jnp.isfinite(watch_c) & _all_finite(new_carry[0])
            warm = c >= _WARMUP_CHUNKS
            reason = jnp.select(
                [~finite, warm & (watch_c > RUNAWAY_FACTOR * guard["best_watch"]),
                 v_rms > VALUE_BOUND_FACTOR * bound,
                 warm & surrogate & (jnp.abs(loss_c) > SURROGATE_FACTOR * mean_rho2),
                 warm & residual & (watch_c > RESIDUAL_RISE * guard["best_watch"])
                 & (watch_c > RESIDUAL_FACTOR * rho2_watched)], [1, 2, 3, 4, 5], 0)
            stop = ~guard["stopped"] & (reason > 0)
            stopped = guard["stopped"] | stop
            better = ~stopped & warm & (watch_c < guard["best_watch"])
            guard = dict(
                stopped=stopped,
                stop_chunk=jnp.where(stop, c, guard["stop_chunk"]),
                reason=jnp.where(stop, reason, guard["reason"]),
                best_watch=jnp.where(better, watch_c, guard["best_watch"]),
                best_chunk=jnp.where(better, c, guard["best_chunk"]),
                best_params=jax.tree.map(lambda a, b: jnp.where(better, a, b), new_carry[0], guard["best_params"]))
            carry = jax.tree.map(lambda a, b: jnp.where(stopped, a, b), carry, new_carry)
            return (carry, guard), (loss_c, watch_c)

        guard = dict(stopped=jnp.bool_(False), stop_chunk=jnp.int32(-1), reason=jnp.int32(0),
                     best_watch=jnp.float32(jnp.inf), best_chunk=jnp.int32(-1), best_params=params)
        ((params, _), guard), (history, watch) = jax.lax.scan(
            chunk, ((params, opt_state), guard), (jax.random.split(k_batch, n_chunks), jnp.arange(n_chunks)))
        # A run that diverged returns its best iterate; one that did not, its last (as always).
        params = jax.tree.map(lambda a, b: jnp.where(guard["stopped"], a, b), guard["best_params"], params)
        report = {k: guard[k] for k in ("stopped", "stop_chunk", "reason", "best_chunk", "best_watch")}
        return params, scale, {"loss": history, "watch": watch}, states, report

    return train, net, n_chunks


def _callables(net):
    """``(params, scale) -> (value, gradient)`` NumPy callables on points (m, n) (float64 out).

    The jitted programs take the parameters as arguments, so every fit of one network shares
    them (one compilation per points shape, not one per fit)."""
    def v(p, scale, s):
        return scale * net.apply(p, s)

    apply_v = jax.jit(jax.vmap(v, in_axes=(None, None, 0)))
    apply_g = jax.jit(jax.vmap(jax.grad(v, argnums=2), in_axes=(None, None, 0)))

    def on_points(apply, p, scale):
        def evaluate(points) -> np.ndarray:
            x = np.asarray(points, dtype=np.float64)
            if x.ndim != 2 or x.shape[1] != net.dim:
                raise ValueError(f"points must have shape (m, {net.dim}), got {x.shape}")
            return np.asarray(apply(p, jnp.float32(scale), jnp.asarray(x, jnp.float32)), dtype=np.float64)

        return evaluate

    return lambda p, scale: (on_points(apply_v, p, scale), on_points(apply_g, p, scale))


def _resolve(config: FitConfig | None, overrides: dict) -> FitConfig:
    config = FitConfig() if config is None else config
    if overrides:
        valid = set(asdict(config))
        bad = sorted(set(overrides) - valid)
        if bad:
            raise TypeError(f"unknown fit option(s) {bad}; valid: {sorted(valid)}")
        config = replace(config, **overrides)
    return config


MAX_DISCOUNT_PER_STEP = 1.0
"""Largest γΔt of a fit: one step may discount by at most e^{−1}. The critic learns V^π of the
averaged dynamics only as Δt → 0 (DESIGN.md §2); at γΔt > 1 a single step's reward ρΔt outweighs
the whole discounted future (γ_d < e^{−1}) and the Euler–Maruyama transitions resolve nothing of
the value's time scale 1/γ, so whatever is learned is not V^π."""


def check_fit_dt(dt, discount_rate: float) -> float:
    """Δt in (0, MAX_DISCOUNT_PER_STEP/γ]: returns it as a float or raises ``ValueError`` naming the range."""
    d = check_dt(dt)
    if d * discount_rate > MAX_DISCOUNT_PER_STEP:
        raise ValueError(f"dt={dt!r} is too large: fitting V^π needs 0 < dt <= {MAX_DISCOUNT_PER_STEP / discount_rate:.4g} "
                         f"(γΔt <= {MAX_DISCOUNT_PER_STEP:g} at the discount rate γ={discount_rate:g}; beyond it one step "
                         f"discounts by more than 1/e and the transitions do not resolve the value's time scale 1/γ)")
    return d


def fit_grid(problem: FixedPolicyProblem, loss: str, cells: Sequence[Cell], *, beta: float | None = None,
             seeds: Sequence[int] = (0,), config: FitConfig | None = None, **overrides) -> list[list[FitResult]]:
    """Train every (cell, seed) pair in ONE jitted program vmapped over the pairs.

    ``config.n_paths`` paths are simulated for every pair and the first ``cell.n_paths`` of them
    used (default: all). Returns ``results[i][j]`` for cell i and seed j.
    """
    config = _resolve(config, overrides)
    L.get(loss, beta)  # validates the name and β with the library's messages
    check_needs(loss)
    cells = list(cells)
    if not cells:
        raise ValueError("cells must contain at least one Cell")
    seeds = [check_seed(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must contain at least one seed")
    for c in cells:
        check_fit_dt(c.dt, problem.discount_rate)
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
        params, scale, history, states, guard = jax.block_until_ready(
            jax.jit(jax.vmap(train))(keys, dts, noises, paths))
    guard = {k: np.asarray(v) for k, v in guard.items()}
    seconds = time.perf_counter() - t0
    steps = np.arange(1, n_chunks + 1) * config.log_every
    out: list[list[FitResult]] = [[] for _ in cells]
    callables = _callables(net)
    for i, (c, seed) in enumerate(pairs):
        p = jax.tree.map(lambda x: x[i], params)
        sc = float(scale[i])
        # pairs are cell-major: pair i belongs to cell i // len(seeds) (equal cells stay apart)
        value, gradient = callables(p, sc)
        diverged = bool(guard["stopped"][i])
        stop = int(guard["stop_chunk"][i])
        best = int(guard["best_chunk"][i]) + 1 if int(guard["best_chunk"][i]) >= 0 else None
        message = None
        if diverged:
            label = loss if beta is None else f"{loss} (β={beta:g})"
            message = (f"fit_value diverged: {label}, Δt={c.dt:g}, seed {seed}: {_REASONS[int(guard['reason'][i])]} "
                       f"in chunk {stop + 1} (updates {stop * config.log_every + 1}–{(stop + 1) * config.log_every}); "
                       f"stopped and kept the best iterate seen, " +
                       (f"chunk {best} (watched loss {float(guard['best_watch'][i]):.4g})" if best else
                        "the initial parameters"))
        out[i // len(seeds)].append(FitResult(
            value=value, gradient=gradient,
            states=np.asarray(states[i], np.float64), params=p, scale=sc,
            history={"step": steps, "loss": np.asarray(history["loss"][i], np.float64),
                     "watch": np.asarray(history["watch"][i], np.float64)}, loss=loss, beta=beta,
            dt=float(c.dt), seed=seed, config=config,
            seconds={"total": seconds, "per_fit": seconds / len(pairs)},
            diverged=diverged, stopped_at=stop * config.log_every if diverged else None, best_chunk=best,
            message=message))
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
      loss: any registered loss name (rl.losses.LOSSES, e.g. ``td``, ``dtd``, ``beta-dtd``,
        ``iv-dtd``, ``ds-dtd``); what it needs besides transitions is simulated with it.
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


__all__ = ["Cell", "FitConfig", "FitResult", "RUNAWAY_FACTOR", "SURROGATE_FACTOR", "VALUE_BOUND_FACTOR", "SIMULATOR_PROVIDES", "watched_quantity", "check_needs", "fit_grid", "fit_value", "fit_values",
           "loss_options", "make_loss"]
