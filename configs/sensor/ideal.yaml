# Sensor group: a perfect tactile skin (the contact mechanics' true taxel forces, at once).
noise_rel: 0.0
noise_floor: 0.0
offset_std: 0.0
drift_std: 0.0
saturation: .inf
latency_frames: 0
dead_fraction: 0.0
