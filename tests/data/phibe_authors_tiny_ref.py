"""A tiny held-action data set from the authors' generator and their PhiBE-2 matrices on it
(haz053ucsd/Optimal_PhiBE @ 7597add: data_generator.linear_dyn_generator_stochastic_const_act_exact_2nd,
phibe_utils.mat_cal_stochastic_2nd / b_cal_2nd, bases.bases_poly = {1, s^2})."""
import json, sys
import torch
from Optimal_PhiBE.data_generator import linear_dyn_generator_stochastic_const_act_exact_2nd
from Optimal_PhiBE.phibe_utils import mat_cal_stochastic_2nd, b_cal_2nd, mat_cal_stochastic, b_cal
from Optimal_PhiBE.bases import bases_poly, d_bases_poly, sec_bases_poly
torch.set_default_dtype(torch.float64)
torch.manual_seed(0)
A = B = sig = 1.0; beta = 0.01; dt = 0.1; b = -2.0
traj, act = linear_dyn_generator_stochastic_const_act_exact_2nd(A, B, sig, b, 6, 3, dt, -3, 3)
rew = -traj ** 2 - act ** 2
out = {"source": "github.com/haz053ucsd/Optimal_PhiBE commit 7597add", "A": A, "B": B, "sigma": sig, "beta": beta,
       "dt": dt, "gain": b, "traj": traj.tolist(), "act": act.tolist(), "reward_rate": rew.tolist(),
       "mat_2nd": mat_cal_stochastic_2nd(traj, bases_poly, d_bases_poly, sec_bases_poly, dt, beta).tolist(),
       "b_2nd": b_cal_2nd(traj, rew, bases_poly).tolist(),
       "mat_1st": mat_cal_stochastic(traj, bases_poly, d_bases_poly, sec_bases_poly, dt, beta).tolist(),
       "b_1st": b_cal(traj, rew, bases_poly).tolist()}
json.dump(out, sys.stdout, indent=1)
