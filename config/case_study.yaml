# The paper's case study (Zhang & Ornik, section V) with a start, target and blind region chosen by
# this project (the paper gives none). See docs/ARCHITECTURE.md "Case study" for how they were chosen.
name: case_study
workspace: [[-8, 8], [-8, 8]]          # m, one [lo, hi] per state dimension
input_bounds: [[-5, 5], [-5, 5]]       # m/s, commanded planar velocity
dynamics: case_study                   # the paper's f, g (eq. dynamicsDrone); simulator only
lipschitz: {L_df: 0.045, L_g: 0.03}
blind_regions: [[[-2, 1], [-1, 3]]]    # list of boxes with no pose measurements
start: [-6.5, -6.5]
target: [6.5, 6.5]
target_tolerance: 0.2                  # m
partition: {coarse_size: 4.0, h_min: 1.0}
exploration: {C_u: 8.0, beta_u: 0.4}
risk: {lambda: 1.0}
control: {rate_hz: 20.0}
sim: {lockstep: true, real_time_factor: 0.0, seed: 0, max_sim_time: 2000.0}
