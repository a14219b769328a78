# Issue 11 item 4: a paper-scale route against the drift. The paper's dynamics and constants (as in
# config/case_study.yaml), start near the lower wall, target near the upper-right corner (13.6 m, about
# 4.5 m/s of drift toward -x1 and -x2 to fight all the way), a 2 x 2 m blind box on the direct route.
# Chosen with the oracle (python -m blind_planner.tools.oracle, true dynamics, evaluation only): among
# starts on x2 = -6.5 and targets on x2 = 6.5 (x1 = -6.5, -5.5, ..., 6.5) with a 2 x 2 m box at the
# midpoint snapped to the 1 m grid, the longest route whose best certified tile path crosses the box
# while a certified tile path around it also exists (docs/ARCHITECTURE.md §7.6).
name: uphill
workspace: [[-8, 8], [-8, 8]]          # m, one [lo, hi] per state dimension
input_bounds: [[-5, 5], [-5, 5]]       # m/s, commanded planar velocity
dynamics: case_study                   # the paper's f, g (eq. dynamicsDrone); simulator only
lipschitz: {L_df: 0.045, L_g: 0.03}
blind_regions: [[[4, 6], [-1, 1]]]     # on the direct route, halfway up
start: [2.5, -6.5]
target: [6.5, 6.5]
target_tolerance: 0.2                  # m
partition: {coarse_size: 4.0, h_min: 1.0}
exploration: {C_u: 8.0, beta_u: 0.4}
risk: {lambda: 1.0, n_samples: 2000}    # 2000 Monte Carlo samples per blind action (default 10^4)
control: {rate_hz: 20.0}
sim: {lockstep: true, real_time_factor: 0.0, seed: 0, max_sim_time: 2000.0}
