# retouch-rl expert-video: an mp4 of the scripted expert on one task, with touch and score.
task: ButtonPress     # one of retouch_rl.envs.TASKS
setting: standard     # one of retouch_rl.envs.SETTINGS[task]
seed: 0               # episode seed
max_steps: 3000       # stop after this many control steps (the task's timeout ends it anyway)
every: 2              # one video frame every N control steps (2 -> 25 frames/s of sim time)
image_size: 128       # camera image size, pixels
out_file: null        # output mp4 (null: expert_<task>_<setting>_seed<seed>.mp4 in the run folder)
