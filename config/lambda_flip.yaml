# Issue 14 item 6: a case study whose lambda flip survives its own noise. The paper's dynamics and every
# constant of config/case_study.yaml; only start, target and blind box differ: a 4.5 m climb against the
# drift in the middle of the workspace with a 3 x 1 m blind band across the direct route. Not tuned: it is
# scenario 010 of the random family `python -m blind_planner.tools.scenario_family --base
# config/case_study.yaml --count 30 --seed 1` (docs/ARCHITECTURE.md §7.5), the family member whose
# lambda = 300 run loses most time going around while lambda = 1 crosses (with the defaults of
# 2026-12-15; the earlier lambda_flip, scenario 006 of seed 0, no longer flips with them). lambda = 1
# crosses the band, lambda = 300 goes around it and is slower, for risk.seed 0-9, risk.n_samples 2000
# and 10000, identification.refit_while_driving false and true (docs/ARCHITECTURE.md §7.8;
# test/test_lambda_flip.py).
name: lambda_flip
workspace: [[-8, 8], [-8, 8]]          # m, one [lo, hi] per state dimension
input_bounds: [[-5, 5], [-5, 5]]       # m/s, commanded planar velocity
dynamics: case_study                   # the paper's f, g (eq. dynamicsDrone); simulator only
lipschitz: {L_df: 0.045, L_g: 0.03}
blind_regions: [[[-1, 2], [0, 1]]]     # across the direct route (3 x 1 tiles)
start: [0.302, -1.914]
target: [-0.241, 2.62]
target_tolerance: 0.2                  # m
partition: {coarse_size: 4.0, h_min: 1.0}
exploration: {C_u: 8.0, beta_u: 0.4}
risk: {lambda: 1.0, n_samples: 2000}    # 2000 Monte Carlo samples per blind action (default 10^4)
control: {rate_hz: 20.0}
sim: {lockstep: true, real_time_factor: 0.0, seed: 0, max_sim_time: 2000.0}
