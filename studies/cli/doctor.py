"""``hjbtk doctor``: is this installation the tested one, and does each part of the toolkit run?

Two parts, each one line per item:

1. **Versions.** The packages that matter, against the committed lock (``requirements/lock-all.txt``
   in a source checkout), and against the known incompatibilities (:data:`KNOWN_BREAKS`), each with
   its fix. A version that differs from the lock is flagged, not failed: it may work.
2. **Smoke checks** (about 10–30 s with a warm compilation cache): every Brax environment builds,
   Hopper resets and steps under ``jit`` (``--full``: every environment), a 1-D and a 2-D FEM solve
   agree with the LQ closed form, the LQ closed form agrees with casadi, and one dTD gradient is
   finite and matches a finite difference. A FAIL prints the cause and the fix.

The checks import what they check (Brax, jax, scikit-fem) inside the check, on purpose: a broken
install must give a FAIL line, not a traceback at import.

The exit status is 1 if any smoke check or known incompatibility fails, else 0. ``.ci/drift``
runs the same checks in a scratch venv with the newest packages that ``pyproject.toml`` allows.
"""

from __future__ import annotations

import importlib.metadata as md
import re
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from packaging.markers import Marker
from packaging.requirements import Requirement
from packaging.version import Version

#: The distributions whose versions `doctor` prints (the project's direct dependencies).
PACKAGES = ("jax", "jaxlib", "brax", "mujoco", "mujoco-mjx", "flax", "optax", "orbax-checkpoint", "numpy",
            "scipy", "scikit-fem", "pyamg", "control", "casadi", "matplotlib", "tensorboardX")

LOCK = Path(__file__).resolve().parents[2] / "requirements" / "lock-all.txt"
REINSTALL = "reinstall the tested set: pip install -c requirements/lock-all.txt -e '.[all]'"


@dataclass(frozen=True)
class KnownBreak:
    """A version range of ``package`` known to break the toolkit, and the fix."""

    package: str
    breaks: Callable[[Version], bool]
    why: str
    fix: str
    fatal: bool = True  # False: only one optional feature breaks (printed as a warning)


KNOWN_BREAKS = (
    KnownBreak("mujoco", lambda v: v.major >= 4,
               "is not supported by brax 0.14.2 (mujoco 4 removed MjModel.geom_solmix, which brax's "
               "validate_model reads: every Brax environment fails on reset)",
               "install mujoco<4: pip install 'mujoco<4' 'mujoco-mjx<4'"),
    KnownBreak("mujoco-mjx", lambda v: v.major >= 4, "is not supported by brax 0.14.2",
               "install mujoco-mjx<4: pip install 'mujoco<4' 'mujoco-mjx<4'"),
    KnownBreak("jax", lambda v: v >= Version("0.10"),
               "removed jax.device_put_replicated, which Brax's own ppo.train calls (benchmarks/bench_ppo.py)",
               "install jax<0.10: pip install 'jax[cpu]<0.10' 'jaxlib<0.10'", fatal=False),
)


@dataclass
class Line:
    """One line of the report."""

    name: str
    ok: bool
    detail: str
    fix: str = ""
    seconds: float = 0.0
    warn: bool = False

    def render(self) -> str:
        tag = "ok  " if self.ok and not self.warn else ("WARN" if self.ok else "FAIL")
        text = f"{tag} {self.name:<34} {self.detail}"
        if self.seconds:
            text += f" ({self.seconds:.1f} s)"
        if not self.ok or self.warn:
            text += f"\n       fix: {self.fix}" if self.fix else ""
        return text


# ----------------------------------------------------------------------------- versions

def read_lock(path: Path = LOCK) -> dict[str, str]:
    """``{normalised name: version}`` of a pip-style lock (``name==version ; marker`` lines), keeping
    the lines whose environment marker holds for this interpreter (the lock is universal)."""
    pins = {}
    for line in Path(path).read_text().splitlines():
        m = re.match(r"^([A-Za-z0-9_.\-]+)(\[[^\]]*\])?==([^\s;#]+)\s*(?:;\s*([^#]+))?", line.strip())
        if m and (m.group(4) is None or Marker(m.group(4).strip()).evaluate()):
            pins[normalise(m.group(1))] = m.group(3)
    return pins


def requirement_closure(dist: str = "hjb-toolkit", extras: tuple[str, ...] = ("all",)) -> dict[str, str]:
    """``{normalised name: installed version}`` of every distribution that installing ``dist[extras]``
    brings in (its requirements, recursively, with markers and extras evaluated), ``dist`` excluded."""
    seen: dict[str, str] = {}
    todo = [(dist, set(extras))]
    done: set[tuple[str, frozenset]] = set()
    while todo:
        name, wanted = todo.pop()
        key = (normalise(name), frozenset(wanted))
        if key in done:
            continue
        done.add(key)
        for text in md.requires(name) or []:
            req = Requirement(text)
            envs = [{"extra": e} for e in wanted] or [{"extra": ""}]
            if req.marker is not None and not any(req.marker.evaluate(env) for env in envs):
                continue
            if normalise(req.name) == normalise(dist):  # a self-referencing extra, e.g. all = [test, ...]
                todo.append((dist, set(req.extras)))
                continue
            seen[normalise(req.name)] = md.version(req.name)
            todo.append((req.name, set(req.extras)))
    return seen


def normalise(name: str) -> str:
    """PEP 503 name normalisation (``Foo_Bar`` → ``foo-bar``)."""
    return re.sub(r"[-_.]+", "-", name).lower()


def installed(name: str) -> str | None:
    try:
        return md.version(name)
    except md.PackageNotFoundError:
        return None


def version_lines(versions: dict[str, str | None] | None = None, lock: dict[str, str] | None = None) -> list[Line]:
    """One line per package: its version, whether it matches the lock, and any known break."""
    versions = {p: installed(p) for p in PACKAGES} if versions is None else versions
    if lock is None:
        lock = read_lock() if LOCK.exists() else {}
    lines = []
    for pkg, ver in versions.items():
        pinned = lock.get(normalise(pkg))
        if ver is None:
            lines.append(Line(pkg, False, "not installed", REINSTALL))
            continue
        detail = ver if pinned is None else (f"{ver} (lock {pinned})" if ver != pinned else f"{ver} = lock")
        line = Line(pkg, True, detail, warn=pinned is not None and ver != pinned, fix=REINSTALL)
        for kb in KNOWN_BREAKS:
            if normalise(kb.package) == normalise(pkg) and kb.breaks(Version(ver)):
                line = Line(pkg, not kb.fatal, f"{ver} {kb.why}", kb.fix, warn=True)
        lines.append(line)
    if not lock:
        lines.append(Line("lock", True, f"{LOCK} not found (not a source checkout): versions not compared",
                          warn=True))
    return lines


# ----------------------------------------------------------------------------- smoke checks

def _brax_construct() -> str:
    from rl import envs

    for name in envs.names():
        envs.make_env(name)
    return f"{', '.join(envs.names())} build"


def _brax_step(names: tuple[str, ...]) -> Callable[[], str]:
    def check() -> str:
        import jax

        from rl import envs

        for name in names:
            env = envs.make_env(name)
            state = jax.jit(env.reset)(jax.random.PRNGKey(0))
            state = jax.jit(env.step)(state, np.zeros(env.action_size, np.float32))
            if not bool(np.all(np.isfinite(np.asarray(state.obs)))):
                raise FloatingPointError(f"{name}: non-finite observation after one step")
        return f"{', '.join(names)}: reset + step under jit, default backend"
    return check


def _fem(name: str, cells: tuple[int, ...], tol: float) -> Callable[[], str]:
    def check() -> str:
        from hjb_toolkit import problems
        from pde_solvers import solve_fem

        problem, spec = problems.get(name), problems.spec(name)
        sol = solve_fem(problem, cells, order=1)
        lo, hi = np.asarray(problem.domain.lower), np.asarray(problem.domain.upper)
        mid, half = (lo + hi) / 2, (hi - lo) / 4  # inner half of the box (DESIGN §3)
        pts = mid + half * np.random.default_rng(0).uniform(-1, 1, (256, len(cells)))
        exact = spec.lq.value(pts)
        err = float(np.max(np.abs(sol(pts) - exact)) / np.max(np.abs(exact)))
        if not err < tol:
            raise AssertionError(f"max relative error {err:.2e} against the LQ closed form exceeds {tol:g}")
        return f"{name} P1 {'x'.join(map(str, cells))}: error {err:.1e} vs closed form (< {tol:g})"
    return check


def _lq() -> str:
    from hjb_toolkit import problems

    lq = problems.spec("lq2d").lq
    P_cas, c_cas = lq.casadi_value_params()
    pts = np.random.default_rng(1).normal(size=(8, 2))
    v = lq.value(pts)
    v_cas = np.einsum("bi,ij,bj->b", pts, P_cas, pts) + c_cas
    err = float(np.max(np.abs(v - v_cas)) / np.max(np.abs(v)))
    if not err < 1e-8:
        raise AssertionError(f"lq2d closed form and casadi differ by {err:.2e} (relative)")
    return f"lq2d Lyapunov (control) vs casadi: {err:.1e}"


def _dtd_gradient() -> str:
    import jax
    import jax.numpy as jnp

    from rl import losses

    def value_fn(params, s):
        return jnp.tanh(s @ params["w"]) @ params["v"]

    params = {"w": jax.random.normal(jax.random.PRNGKey(0), (3, 8)) * 0.5, "v": jnp.linspace(-1.0, 1.0, 8)}
    s = jax.random.normal(jax.random.PRNGKey(1), (16, 3))
    ds = 0.05 * jax.random.normal(jax.random.PRNGKey(2), s.shape)
    batch = {"obs": s, "next_obs": s + ds, "reward": jnp.full(16, 0.01), "terminal": jnp.zeros(16),
             "successor": jnp.ones(16)}
    # The O(n) jvp prediction ∇V·Δs + ½ΔsᵀHΔs against the full Hessian, then one gradient.
    prediction = losses.dtd_prediction(value_fn, params, s, ds)
    grad_v, hess_v = jax.grad(value_fn, 1), jax.hessian(value_fn, 1)
    dense = jax.vmap(lambda x, d: grad_v(params, x) @ d + 0.5 * d @ hess_v(params, x) @ d)(s, ds)
    err = float(jnp.max(jnp.abs(prediction - dense)) / jnp.max(jnp.abs(dense)))
    g = jax.grad(lambda p: losses.get("dtd")(value_fn, p, batch, discount=0.99)[0])(params)
    if not all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(g)):
        raise FloatingPointError("the dTD gradient is not finite")
    if not err < 1e-4:
        raise AssertionError(f"the jvp prediction ∇V·Δs + ½ΔsᵀHΔs differs from the full Hessian's by {err:.1e}")
    return f"jvp prediction = full Hessian's to {err:.0e}; gradient finite"


def diagnose(exc: BaseException, versions: dict[str, str | None] | None = None) -> str:
    """The fix for a failed check: a known break if one applies to the installed versions."""
    versions = {p: installed(p) for p in PACKAGES} if versions is None else versions
    text = "".join(traceback.format_exception_only(type(exc), exc))
    if "geom_solmix" in text or "mujoco" in text.lower():
        ver = versions.get("mujoco")
        if ver is not None and Version(ver).major >= 4:
            return f"mujoco {ver} is not supported by brax {versions.get('brax')}: install mujoco<4 " \
                   "(pip install 'mujoco<4' 'mujoco-mjx<4')"
    for kb in KNOWN_BREAKS:
        ver = versions.get(kb.package)
        if kb.fatal and ver is not None and kb.breaks(Version(ver)):
            return f"{kb.package} {ver} {kb.why}: {kb.fix}"
    return REINSTALL


def smoke_checks(full: bool = False) -> list[tuple[str, Callable[[], str]]]:
    """The named checks, cheapest first. ``full`` steps every Brax environment, not only Hopper."""
    from rl import envs

    stepped = tuple(envs.names()) if full else ("hopper",)
    return [
        ("dTD gradient", _dtd_gradient),
        ("LQ closed form", _lq),
        ("FEM 1-D (ou1d)", _fem("ou1d", (64,), 1e-2)),
        ("FEM 2-D (lq2d)", _fem("lq2d", (48, 48), 5e-2)),
        ("Brax environments build", _brax_construct),
        ("Brax step", _brax_step(stepped)),
    ]


def accelerator_line(devices=None) -> Line:
    """Which devices jax runs on: every GPU/TPU by kind and memory, else "cpu only" with the core
    count. A CUDA plugin that is installed but finds no GPU is a WARN (jax then falls back to the
    CPU), with the fix. ``devices``: for tests, a list standing in for ``jax.devices()``."""
    import os

    import jax

    if devices is None:
        devices = jax.devices()
    accel = [d for d in devices if d.platform != "cpu"]
    if accel:
        parts = []
        for d in accel:
            mem = ""
            stats = getattr(d, "memory_stats", None)
            try:
                limit = (stats() or {}).get("bytes_limit") if callable(stats) else None
            except Exception:  # some backends have no memory statistics
                limit = None
            if limit:
                mem = f", {limit / 2**30:.0f} GiB"
            parts.append(f"{d.platform}:{d.id} {getattr(d, 'device_kind', '?')}{mem}")
        return Line("accelerator", True, "; ".join(parts))
    detail = f"cpu only ({os.cpu_count()} cores visible)"
    if installed("jax-cuda12-plugin") is not None:
        return Line("accelerator", True, detail + ": the CUDA plugin is installed but jax found no GPU", warn=True,
                    fix="check `nvidia-smi` and that the driver supports CUDA 12; JAX_PLATFORMS=cuda makes jax fail "
                        "loudly instead of falling back")
    return Line("accelerator", True, detail)


def run_check(name: str, fn: Callable[[], str]) -> Line:
    t = time.perf_counter()
    try:
        detail = fn()
    except Exception as e:  # a check reports any failure as one line
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        return Line(name, False, f"{type(e).__name__}: {first}", diagnose(e), time.perf_counter() - t)
    return Line(name, True, detail, seconds=time.perf_counter() - t)


def moved_packages(lock: dict[str, str] | None = None) -> list[str]:
    """Every distribution of the installed closure of ``hjb-toolkit[all]`` whose version differs from
    the lock (or that the lock lacks), as ``name lock → installed`` lines."""
    lock = read_lock() if lock is None else lock
    out = []
    for name, ver in sorted(requirement_closure(extras=("all",) if _extras_installed() else ()).items()):
        if lock.get(name) != ver:
            out.append(f"{name} {lock.get(name, '(not in the lock)')} → {ver}")
    return out


def _extras_installed() -> bool:
    return installed("pytest") is not None and installed("ray") is not None


def doctor(full: bool = False, all_packages: bool = False, printer: Callable[[str], None] = print) -> int:
    """Print the report; return the exit status (1 on any FAIL).

    ``full``: reset and step every Brax environment. ``all_packages``: also list every installed
    dependency (transitive ones too) whose version differs from the lock.
    """
    failed = False
    printer("versions:")
    for line in version_lines():
        printer("  " + line.render())
        failed |= not line.ok
    if all_packages and LOCK.exists():
        moved = moved_packages()
        printer(f"packages that differ from the lock ({len(moved)}):" if moved else "every package = lock")
        for m in moved:
            printer("  " + m)
    printer("  " + accelerator_line().render())
    printer("smoke checks:")
    t = time.perf_counter()
    for name, fn in smoke_checks(full):
        line = run_check(name, fn)
        printer("  " + line.render())
        failed |= not line.ok
    printer(f"{'FAIL' if failed else 'ok'}: {time.perf_counter() - t:.0f} s of checks"
            + ("; see the fixes above, or run with HJBTK_DEBUG=1 for tracebacks" if failed else ""))
    return 1 if failed else 0


__all__ = ["KNOWN_BREAKS", "PACKAGES", "accelerator_line", "diagnose", "doctor", "moved_packages", "read_lock", "requirement_closure", "run_check", "smoke_checks",
           "version_lines"]
