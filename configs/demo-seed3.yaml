# configs/demo.yaml with seed 3 (another start layout and draws), for benchmarks/live_vs_batch.py.
n_uavs: 20
speed_m_s: 20
model: {name: cap, beta: 2}
seed: 3
mission:
  start_s: 60
  duration_s: 3000
  cruise_alt_m: 100
  alt_spacing_m: 5
sim:
  speedup: 20
radio: {enabled: true, loss_probability: 0.0}
hello_transport: {mode: multicast, port: 14650}
