"""Reference numbers of the authors' Optimal-PhiBE (haz053ucsd/Optimal_PhiBE @ 7597add) on the 1-D LQR of
comparison_1D_stochastic.ipynb (A = B = sig = Q = R = 1, beta = 0.01, dt = 2), the notebook's settings."""
import json, sys
import torch
from Optimal_PhiBE.problems import LQR1DProblem
from Optimal_PhiBE.utils import LQR_1D_true_solution, LQR_1D_PhiBE_true_solution_1st_order, LQR_1D_PhiBE_true_solution_2nd_order
from Optimal_PhiBE.bases import bases_poly, d_bases_poly, sec_bases_poly, bases_2d
from Optimal_PhiBE.main_phibe import phibe_finder_1D_LQR
torch.set_default_dtype(torch.float64)
A = B = sig = R = Q = 1; beta = 0.01; dt = 2
problem = LQR1DProblem(A=A, B=B, sig=sig, R=R, Q=Q)
true_b, true_V = LQR_1D_true_solution(A, B, Q, R, sig, beta)
out = {"source": "github.com/haz053ucsd/Optimal_PhiBE commit 7597add (main_phibe.phibe_finder_1D_LQR)",
       "problem": dict(A=A, B=B, sigma=sig, Q=Q, R=R, beta=beta, dt=dt),
       "settings": dict(b_init=-1.2, batch_size=10000, I=6, m=10000 // 6, m_Q=10000 // 6, bd_s=[-3, 3], bd_b=[-3, 3],
                        num_iter=80, Q_method="Galerkin", simple_basis=False, deterministic=True),
       "true_gain": float(true_b),
       "phibe_fixed_point_gain": {"1": float(LQR_1D_PhiBE_true_solution_1st_order(A, B, Q, R, sig, beta, dt)[0]),
                                  "2": float(LQR_1D_PhiBE_true_solution_2nd_order(A, B, Q, R, sig, beta, dt)[0])},
       "runs": {}}
seeds = range(int(sys.argv[1]) if len(sys.argv) > 1 else 10)
for order in (1, 2):
    finals, curves = [], []
    for seed in seeds:
        torch.manual_seed(seed)
        b_val, dist, _ = phibe_finder_1D_LQR(beta, -1.2, torch.tensor([1., -1., -1., -1.]), -3, 3., -3., 3., 
                                             lambda s, a: -Q * s**2 - R * a**2, False, bases_poly, d_bases_poly,
                                             sec_bases_poly, bases_2d, 80, True, "Galerkin", 80, 10000 // 6,
                                             10000 // 6, 6, 0.01, dt, order, true_V, problem)
        b = [float(x) for x in b_val]
        finals.append(b[-1]); curves.append(b[:10])
    out["runs"][str(order)] = {"seeds": list(seeds), "final_gain": finals, "first_10_gains_per_seed": curves}
json.dump(out, sys.stdout, indent=1)
