# retouch-rl show-env: a PNG of the three views and the five tactile pads of one task.
task: BottleGrasp     # one of retouch_rl.envs.TASKS
setting: standard     # one of retouch_rl.envs.SETTINGS[task]
seed: 0               # episode seed (randomization)
expert_steps: 200     # scripted-expert control steps before the snapshot (0: the reset state)
image_size: 224       # camera image size, pixels (the env default is 96, the paper's 224)
out_file: null        # output PNG (null: show_env_<task>_<setting>.png in the run folder)
image: true           # false: only list the setting's parameters
setting_params: null  # e.g. '{pull_rate: 300}' (listed by this recipe)
