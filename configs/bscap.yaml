# BS-CAP (Devaraju, Ihler, Kumar, IEEE TAES 60(6), 2024) against CAP and the repel model:
# the time-averaged fraction of UAVs with a multi-hop path to a base station at mid-bottom
# of the map (swarm.base_station_enu_m, the bs_connected column) for every model. The
# authors' BS-CAP script sweeps beta in {0.5, 1.5, 2.5}. 20 UAVs at 20 m/s, 30 runs of
# 8000 s as in the paper's sweep; docs/results.md has its figures.
experiment:
  runs: 30
  seed: 1
  duration_s: 8000
  n_uavs: [20]
  speeds_m_s: [20]
  models:
    - {name: bscap, beta: [0.5, 1.5, 2.5]}
    - {name: cap, beta: [0.5, 2]}
    - {name: pheromone}
swarm:
  base_station_enu_m: [3000, 0]
