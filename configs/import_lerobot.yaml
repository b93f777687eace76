# retouch-rl import-lerobot: a LeRobot v3.0 folder as a new retouch-rl dataset (docs/dataset.md).
# Example: retouch-rl import-lerobot data.dir=data/xht_sim_lerobot out_dir=data/xht_sim_back
data:          # the dataset to read
  dir: null    # the LeRobot folder
out_dir: null  # the retouch-rl dataset folder to write; absent or empty
layout: null   # a tactile layout file (e.g. examples/my_hand.yaml) for a recording without retouch-rl's metadata; null: the stored or built-in one
views: null    # the observation.images.<view> features to keep, e.g. [front,wrist]; null: all
