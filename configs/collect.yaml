# retouch-rl collect: scripted-expert demonstrations into a dataset folder (docs/dataset.md).
# Example: retouch-rl collect task=all episodes=129 out_dir=data/xht_sim   (7 x 129 ~ the paper's 900)
defaults:
  - sensor: default   # the tactile skin's errors; sensor=ideal for the true taxel forces
  - _self_
task: all             # a registered task (the built-ins and those of task_modules) or all (every built-in task and task_modules')
task_modules: null    # tasks of your own to import first: a list of .py files or module names, e.g. [examples/tutorial_task.py]
episodes: 10          # successful demonstrations wanted per task (>= 2: one is held out for testing); rerunning resumes up to this
setting: standard     # one of SETTINGS[task]
setting_params: null  # overrides of the setting's parameters, e.g. {height: 0.06}, or per task {ButtonPress: {x: 0.56}} (retouch-rl show-env lists them)
out_dir: null         # dataset folder (created; an existing one is resumed); null: demos/ in the run folder
image_size: 96        # camera images, pixels (224 in the paper)
collector: auto       # auto (single for 1 worker, else multi_sync) | single (in this process) | multi_sync | multi_async | distributed | ray (pip install 'retouch-rl[distributed]')
workers: auto         # env processes (auto: min(2, cpu count) with collector=auto, 1 for single, 2 for the others); worker w of a run has its own seed (round_seed), so a rerun never replays one
frames_per_batch: 200 # env steps per worker per collector batch
max_attempts_factor: 5  # give up on a task after factor * (episodes still missing) + 10 attempts in one run
test_fraction: 0.1111111111111111  # held-out share (the paper's 100 of 900)
seed: 0               # env seeds of every worker and round (round_seed) and the split
progress: true        # a progress bar
