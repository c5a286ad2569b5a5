# `make run`: 20 simulated UAVs fly CAP (beta = 2) at 20 m/s over the paper's 6 km x 6 km area,
# one sim-vehicle process and one cap-companion per UAV, hellos over loopback multicast.
# The search lasts 3000 s of simulated time (CAP reaches 90 % coverage near 1600 s in the
# batch simulator); at speedup 20 the whole run takes about five and a half minutes of wall
# time (the simulator waits for companions that fall behind: sim.pace_max_lag_s).
n_uavs: 20
speed_m_s: 20
model: {name: cap, beta: 2}
seed: 1
mission:
  start_s: 60
  duration_s: 3000
  cruise_alt_m: 100
  alt_spacing_m: 5
sim:
  speedup: 20
radio: {enabled: true, loss_probability: 0.0}
hello_transport: {mode: multicast, port: 14650}
