# Sensitivity of the paper sweep at 20 UAVs, 20 m/s to one choice the paper leaves open
# (hop2: 2-cell hops, as the authors' code). Everything else is configs/paper.yaml's,
# written out here: a key left out would take the defaults (the live profile), not the
# paper's. See docs/results.md.
experiment:
  runs: 30
  seed: 1
  duration_s: 8000
  n_uavs: [20]
  speeds_m_s: [20]
  models:
    - {name: cap, beta: [0.5, 2, 3, 4]}
    - {name: cacoc2, flock_weight: [0.3, 0.6, 0.9]}
    - {name: pheromone}
swarm:
  grid: {n_cells_x: 60, n_cells_y: 60, cell_size_m: 100}
  tx_m: 1000
  pheromone: {evaporation: 0.006, diffusion: 0.006, step_s: 1}
  # Paper: a decision every 5 s at 20 m/s and 10 s at 40 m/s, hop = distance flown in it.
  # The idealised reading the figures in docs/results.md were made with: a fixed 50 m capture
  # (the live default, reach_rule: loiter, follows the autopilot's loiter radius instead).
  # hop_cells 2: the authors' code, 2 cells at every speed (the one change)
  timing: {decision_interval_s: null, hop_cells: 2, waypoint_capture_m: 50,
           reach_rule: capture}
  hello: {period_s: 2, patch_cells: 5, neighbor_timeout_s: 6}
  collision: {buffer_m: 200, horizon_s: 2, enabled: true}
  start: {center_enu_m: [3000, 300], spread_m: 400, heading_deg: 0}
  metric_period_s: 10
physics_dt_s: 0.5
hello_loss_probability: 0.0
# Vehicles fly to each waypoint as ArduPlane does in GUIDED (what the live swarm's autopilot
# does); "track" follows the straight line instead.
vehicle_guidance: guided
guidance: {loiter_radius_m: 60}
