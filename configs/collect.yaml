# retouch-rl collect: scripted-expert demonstrations into a dataset folder (docs/dataset.md).
# Example: retouch-rl collect task=all episodes=129 out=data/xht_sim   (7 x 129 ~ the paper's 900)
defaults:
  - sensor: default   # the tactile skin's errors; sensor=ideal for the true taxel forces
  - _self_
task: all             # a task name (retouch_rl.envs.TASKS) or all (every implemented task)
episodes: 10          # successful demonstrations wanted per task (>= 2: one is held out for testing); rerunning resumes up to this
setting: standard     # one of SETTINGS[task]
setting_params: null  # overrides of the setting's parameters, e.g. {height: 0.06}, or per task {ButtonPress: {x: 0.56}} (retouch-rl show-env lists them)
out: null             # dataset folder (created; an existing one is resumed)
image_size: 96        # camera images, pixels (224 in the paper)
num_workers: auto     # env processes (auto: min(2, cpu count)); 1 runs in this process
frames_per_batch: 200 # env steps per worker per collector batch
max_attempts_factor: 5  # give up on a task after factor * (episodes still missing) + 10 attempts in one run
test_fraction: 0.1111111111111111  # held-out share (the paper's 100 of 900)
seed: 0
progress: true
