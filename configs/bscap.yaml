# BS-CAP (Devaraju, Ihler, Kumar, IEEE TAES 60(6), 2024) against CAP and the repel model:
# the time-averaged fraction of UAVs with a multi-hop path to a base station at mid-bottom
# of the map (swarm.base_station_enu_m, the bs_connected column) for every model. The
# authors' BS-CAP script sweeps beta in {0.5, 1.5, 2.5}. A small sweep (the machine is
# shared): 20 UAVs at 20 m/s, 4 runs of 3000 s; docs/results.md has its figures.
experiment:
  runs: 4
  seed: 1
  duration_s: 3000
  n_uavs: [20]
  speeds_m_s: [20]
  models:
    - {name: bscap, beta: [0.5, 1.5, 2.5]}
    - {name: cap, beta: [0.5, 2]}
    - {name: pheromone}
swarm:
  base_station_enu_m: [3000, 0]
