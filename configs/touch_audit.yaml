# retouch-rl touch-audit: does touch decide each task's outcome? (retouch_rl/envs/touch_audit.py)
# Example: retouch-rl touch-audit                         (all tasks, their own settings, 20 seeds)
#          retouch-rl touch-audit 'tasks=[ButtonPress,CobGrasp]' seeds=3 vision=false
tasks: all            # all, one task, or a list [A,B] of retouch_rl.envs.TASKS
settings: own         # own: each task's standard and challenging settings; or one setting, or a list [standard,pull]
seeds: 20             # episodes 0..seeds-1 per expert and per swept value
workers: auto         # processes (auto: min(2, cpu count)); 1 runs in this process
vision: true          # run the vision probe (renders two episodes that differ only in hidden properties)
image_size: 96        # the probe's view size, pixels
progress: true        # a progress bar
out_dir: null         # null: Hydra's run folder
