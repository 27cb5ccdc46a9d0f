"""lq2d: the box optimum J* on the ±4 std box (the env's) against a ±8 std box at the same mesh width,
and the whole-space LQR J, on the env's initial states (inner half of the ±4 box)."""
import time, numpy as np, jax, jax.numpy as jnp
from rl import envs as rl_envs, sde_env
from studies.control import compute as control
from pde_solvers import policy_iteration
from pde_solvers.optimal import feedback_evaluator
env = rl_envs.make_env(sde_env.env_name("lq2d"))
s0 = control.initial_states(env, 0, 256)
lq = env.spec.lq
opt = lq.optimal()
j_lqr = float(np.mean(opt.value(s0)))
print("env box", env.domain.lower, env.domain.upper, "J_LQR", j_lqr)
for n_std, cells in ((4, 48), (8, 96), (4, 96)):
    box = lq.box(n_std) if n_std != 4 else env.domain
    t = time.perf_counter()
    with jax.enable_x64(True):
        res = policy_iteration(env.agent_sde, control._initial_guess(env), box, env.discount_rate, cells,
                               action_bounds=(-1.0, 1.0), tol=1e-6, averaging="quadrature")
        ev = feedback_evaluator(env.agent_sde, box, env.discount_rate, res.axes)
        zero = ev(np.zeros_like(res.actions), cells)
    js = float(np.mean(res.value(s0))); jr = float(np.mean(zero(s0)))
    print(f"±{n_std} std, {cells} cells: J*={js:.5f}  J_ref(a=0)={jr:.5f}  (J*-J_LQR)/|J_LQR|={(js-j_lqr)/abs(j_lqr):+.4%}  "
          f"{time.perf_counter()-t:.0f} s", flush=True)
