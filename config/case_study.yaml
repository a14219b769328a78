# The paper's case study (Zhang & Ornik, section V) with a start, target and blind region chosen by
# this project (the paper gives none): a tall, narrow blind box across the westward route.
# How they were chosen and how the numbers compare with the paper: docs/ARCHITECTURE.md §7.
name: case_study
workspace: [[-8, 8], [-8, 8]]          # m, one [lo, hi] per state dimension
input_bounds: [[-5, 5], [-5, 5]]       # m/s, commanded planar velocity
dynamics: case_study                   # the paper's f, g (eq. dynamicsDrone); simulator only
lipschitz: {L_df: 0.045, L_g: 0.03}
blind_regions: [[[1, 3], [-3, 3]]]     # list of boxes with no pose measurements (2 x 6 tiles)
start: [6.0, 1.5]
target: [-1.5, 1.5]
target_tolerance: 0.2                  # m
partition: {coarse_size: 4.0, h_min: 1.0}
exploration: {C_u: 8.0, beta_u: 0.4}
risk: {lambda: 1.0, n_samples: 2000}    # 2000 Monte Carlo samples per blind action (default 10^4)
control: {rate_hz: 20.0}
sim: {lockstep: true, real_time_factor: 0.0, seed: 0, max_sim_time: 2000.0}
