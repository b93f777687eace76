# Sensor group: the simulated tactile skin's errors (retouch_rl.envs.sensor.SensorConfig).
# sensor=ideal turns them all off. Per taxel and axis:
noise_rel: 0.03       # noise std as a share of the force
noise_floor: 0.01     # noise std floor, N
offset_std: 0.02      # zero offset drawn per episode, N
drift_std: 0.005      # per-finger random-walk drift, N / sqrt(s)
saturation: 8.0       # each axis clipped to +-saturation, N
latency_frames: 1     # reported frame is this many control steps old (20 ms each)
dead_fraction: 0.01   # share of taxels that read 0, drawn per episode
