# retouch-rl export-lerobot: a retouch-rl dataset as a LeRobot v3.0 folder (docs/dataset.md).
# Example: retouch-rl export-lerobot data.dir=data/xht_sim out_dir=data/xht_sim_lerobot video=true
data:                        # the dataset to read
  dir: null                  # its folder (written by `retouch-rl collect`)
out_dir: null                # the LeRobot folder to write; must not exist
video: false                 # true: one lossless MP4 per view and data file; false: PNG frames in the parquet rows
data_files_size_in_mb: 100   # start a new data file past this size, as LeRobot does
chunks_size: 1000            # data files per chunk folder
robot_type: retouch_sim_hand # info.json's robot_type
