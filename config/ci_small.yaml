# A small closed-loop scenario for CI: the case-study dynamics on an 8 m x 8 m workspace with a
# 3 x 2 m blind region on the straight route from start to target (down, with the drift).
name: ci_small
workspace: [[-4, 4], [-4, 4]]
input_bounds: [[-5, 5], [-5, 5]]
dynamics: case_study
lipschitz: {L_df: 0.045, L_g: 0.03}
blind_regions: [[[-1, 2], [-1, 1]]]
start: [0.5, 3.0]
target: [0.5, -3.0]
target_tolerance: 0.2
partition: {coarse_size: 4.0, h_min: 1.0}
exploration: {C_u: 8.0, beta_u: 0.4}
risk: {lambda: 1.0, n_samples: 2000}
control: {rate_hz: 20.0}
sim: {lockstep: true, real_time_factor: 0.0, seed: 0, max_sim_time: 60.0}
