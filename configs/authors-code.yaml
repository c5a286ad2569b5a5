# The authors' own simulator as a profile (sd916/Connectivity-Aware-Pheromone-Mobility-Models,
# CAP_mobility_model/pheromone.py and main_connect.py; MIT). Every key below that differs from
# the defaults is one of their semantics; docs/models.md ("The authors' simulator as a
# profile") says which function of theirs each follows. Their script runs 2005 s and 20
# episodes; the sweep here keeps the paper's 8000 s so that Tc is not censored at 2005 s.
experiment:
  runs: 30
  seed: 1
  duration_s: 8000
  n_uavs: [20, 40]
  speeds_m_s: [20, 40]
  models:
    - {name: cap, beta: [0.5, 2, 3, 4]}
swarm:
  grid: {n_cells_x: 60, n_cells_y: 60, cell_size_m: 100}
  tx_m: 1000
  pheromone: {evaporation: 0.006, diffusion: 0.006, step_s: 1}
  # hop_dist 2 at every speed; a decision only within waypoint_radius 50 m of the one-step
  # prediction; no cell-entry trigger, no timeout.
  timing: {hop_cells: 2, waypoint_capture_m: 50, reach_rule: capture,
           decision_timeout_factor: null, cell_entry_trigger: false, predict_s: 1}
  # One channel every UAV reads (position, heading, speed, next waypoint of all), all
  # sending on even seconds; whole maps merged between true-range neighbours.
  hello: {period_s: 2, patch_cells: 0, neighbor_timeout_s: 6, channel: global,
          phase: synchronous, chain_merge: true}
  # airspace(): projected 1 s ahead, squared distance < 2 x 200^2, escape legs of 60 m.
  collision: {rule: authors, buffer_m: 200, horizon_s: 1, escape_leg_m: 60, enabled: true}
  # Start: uniform +-200 m around (3000, 300), heading north, first waypoint by the
  # all-headings rule (controller state 1).
  start: {center_enu_m: [3000, 300], spread_m: 400, heading_deg: 0,
          first_decision: all_headings}
  # turn_buffer 40 m: the next decision is the least P' over all 8 headings.
  border: {rule: all_headings, buffer_m: 40}
  # get_neighbor_pheromone_weight pads beyond the map with 4; candidates off the map are
  # offered (P' clipped to 1 in W, as theirs).
  outside_pheromone: 4
  candidates_off_map: true
  # NCC, ANC and coverage every second; Tc read from those 1 s samples. Their Jain index
  # (frequency[1:-1, 1:-1]) strips only their padding ring: all 60 x 60 cells.
  metric_period_s: 1
  metrics: {tc_from_samples: true, fairness_cells: all}
physics_dt_s: 1
hello_loss_probability: 0.0
vehicle_guidance: authors
point_mass: {turn_deg_per_m: 3}
