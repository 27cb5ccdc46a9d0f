"""The dimension study's fits on GIVEN transitions (the same data for every method of a seed).

``rl.evaluation.fit_value`` simulates its own data, started uniformly in a box; the families of
``hjb_toolkit.highdim`` live on Rᵈ, and the study must hand every method the same transitions
(paired seeds). :func:`fit_critic` is therefore fit_value's training step (Algorithm 1 with its
normalisations, rl.evaluation's module docstring) on a buffer that is passed in:

- the losses are ``rl.losses`` (``L.get``) with fit_value's options (second order, target s′,
  no masking: there are no walls), rescaled by 1/Δt^order (``L.dt_order``);
- V = scale·MLP((s − c)/w), ``rl.networks.value_network`` normalised to the box mean ± 3 std of the
  buffer's states, scale = RMS(r/Δt)/γ;
- Adam with a cosine decay to 5 %, minibatches drawn uniformly with replacement, semi-gradients;
- divergence: after every chunk of updates the loss and parameters are checked on the host; a
  non-finite chunk stops the fit, which keeps the last finite parameters and reports it.

:func:`quadratic_feature_map` is the feature map of LSTD/PhiBE in any d: the (d + 1)(d + 2)/2
monomials of degree ≤ 2 (``pde_solvers.meshfree.monomial_features``, which builds the exponents
graded, as ``rl.expected.polynomial_features`` orders them).

:class:`PeakMemory` measures a method's memory: the peak resident set size of the process sampled
every 5 ms by a thread while the method runs, minus the resident size when it started (XLA's
buffers are outside Python's heap, so ``tracemalloc`` would not see them, and ``ru_maxrss`` is the
whole process's high-water mark, which never falls).
"""

from __future__ import annotations

import functools
import math
import os
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from rl import losses as L
from rl.evaluation import FitConfig, loss_options
from rl.expected import FeatureMap
from rl.networks import value_network

CHUNK = 100
"""Updates per jitted chunk of :func:`fit_critic` (the divergence check runs between chunks)."""


@functools.lru_cache(maxsize=16)
def quadratic_feature_map(d: int) -> FeatureMap:
    """φ(s) = all monomials of total degree ≤ 2 in s (p = (d + 1)(d + 2)/2), constant first."""
    from pde_solvers.meshfree import monomial_features

    phi = monomial_features(int(d), 2)
    return FeatureMap(fn=phi, size=phi.count, dim=int(d), label="quadratic monomials")


def fit_critic(batch: dict, loss_name: str, *, dt: float, discount_rate: float, updates: int, batch_size: int,
               learning_rate: float, hidden: tuple[int, ...], seed: int) -> dict:
    """Train a value MLP with loss ``loss_name`` on the transitions ``batch`` (``Transitions.as_batch``,
    float32). Returns {"value": points (m, d) → (m,) float64, "diverged", "message", "final_loss"}."""
    loss_fn = L.get(loss_name)
    opts = loss_options(loss_fn, FitConfig())
    opts.pop("mask_reflected", None)
    factor = float(dt) ** (-float(L.dt_order(loss_name)))
    data = {k: jnp.asarray(v, jnp.float32) for k, v in batch.items() if k != "action"}
    obs = np.asarray(data["obs"], np.float64)
    mean, std = obs.mean(axis=0), np.maximum(obs.std(axis=0), 1e-6)
    net = value_network(mean - 3 * std, mean + 3 * std, hidden=tuple(hidden), activation="tanh")
    reward = np.asarray(data["reward"], np.float64)
    scale = float(max(np.sqrt(np.mean((reward / dt) ** 2)) / discount_rate, 1e-3))
    discount = jnp.float32(math.exp(-discount_rate * dt))
    n_data = int(data["reward"].shape[0])
    n_chunks = max(1, -(-int(updates) // CHUNK))
    optimizer = optax.adam(optax.cosine_decay_schedule(learning_rate, n_chunks * CHUNK, alpha=0.05))
    key = jax.random.PRNGKey(int(seed))
    k_net, k_batch = jax.random.split(key)
    params = net.init(k_net)
    opt_state = optimizer.init(params)

    def value_fn(p, s):
        return scale * net.apply(p, s)

    @jax.jit
    def chunk(params, opt_state, k):
        def update(carry, kk):
            params, opt_state = carry
            idx = jax.random.randint(kk, (batch_size,), 0, n_data)
            mb = jax.tree.map(lambda x: x[idx], data)
            (loss, _), grads = jax.value_and_grad(
                lambda p: loss_fn(value_fn, p, mb, discount=discount, **opts), has_aux=True)(params)
            grads = jax.tree.map(lambda g: factor * g, grads)
            upd, opt_state = optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, upd), opt_state), factor * loss

        (params, opt_state), losses = jax.lax.scan(update, (params, opt_state), jax.random.split(k, CHUNK))
        return params, opt_state, jnp.mean(losses)

    diverged, message, last = False, "", math.nan
    for c in range(n_chunks):
        new_params, new_state, loss = chunk(params, opt_state, jax.random.fold_in(k_batch, c))
        loss = float(loss)
        finite = math.isfinite(loss) and all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(new_params))
        if not finite:
            diverged, message = True, f"non-finite loss or parameters in chunk {c + 1}/{n_chunks}; kept chunk {c}"
            break
        params, opt_state, last = new_params, new_state, loss
    v = jax.jit(jax.vmap(lambda s: value_fn(params, s)))

    def value(points):
        p = jnp.asarray(np.asarray(points, np.float32))
        return np.asarray(v(p), np.float64)

    return dict(value=value, diverged=diverged, message=message, final_loss=last)


def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


class PeakMemory:
    """``with PeakMemory() as m: ...`` then ``m.peak_bytes``: the largest resident set size seen
    (sampled every ``interval`` s) minus the one at entry (module docstring); ``m.seconds``: wall time."""

    def __init__(self, interval: float = 0.005):
        self.interval = interval
        self.peak_bytes = 0
        self.seconds = 0.0

    def __enter__(self):
        self._start = _rss_bytes()
        self._peak = self._start
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._t0 = time.perf_counter()
        self._thread.start()
        return self

    def _watch(self):
        while not self._stop.is_set():
            self._peak = max(self._peak, _rss_bytes())
            self._stop.wait(self.interval)

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self._t0
        self._stop.set()
        self._thread.join()
        self._peak = max(self._peak, _rss_bytes())
        self.peak_bytes = max(0, self._peak - self._start)
        return False


__all__ = ["CHUNK", "PeakMemory", "fit_critic", "quadratic_feature_map"]
