# retouch-rl dataset-plot: tactile force per finger over time, with contact-onset marks, per task.
data:                  # the dataset to read
  dir: null            # its folder
out_dir: null          # output folder (null: <data.dir>_plots next to the dataset)
episodes_per_task: 3   # episodes drawn per task (seeded)
threshold: 1.0         # contact onset: first frame where any taxel's force norm exceeds this (SPEC 8)
seed: 0                # which episodes are drawn
