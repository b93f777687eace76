"""Print a dataset's tasks, episode counts, steps, bytes on disk, split sizes and statistics.

``retouch-rl dataset-info data.dir=<dataset folder> [verify=true]``: ``verify`` also checks that episode
folders hold no unknown file, every stored file's crc32 and every taxel/action/proprio value for
NaN (a full read of the dataset).
"""
from __future__ import annotations

from collections import Counter

from omegaconf import DictConfig

from retouch_rl.data import DemoDataset
from retouch_rl.training.runtime import check_data_dir


def _vec(x, n: int = 6) -> str:
    vals = [f"{float(v):+.3g}" for v in x[:n]]
    return "[" + ", ".join(vals) + (", ..." if len(x) > n else "") + "]"


def describe(ds: DemoDataset) -> str:
    m, split, st = ds.meta, ds.split, ds.stats
    per_task = Counter(m.episode_tasks)
    steps = Counter()
    for e in ds.episodes:
        steps[e.task] += e.length
    size = ds.bytes_on_disk()
    lines = [
        f"dataset      {ds.root}",
        f"schema       v{m.schema_version}, layout {m.layout.name} ({m.layout_fingerprint}), {m.fps:g} Hz, views {list(m.views)} {tuple(m.image_shape)}",
        f"episodes     {len(ds)}, steps {ds.num_steps}, bytes on disk {size / 2**20:.1f} MiB ({size / max(ds.num_steps, 1):.0f} bytes/step)",
        f"split        {split.split_id}: train {len(split.train)} / test {len(split.test)} episodes (seed {split.seed}, test fraction {split.test_fraction:.3f})",
        "tasks:",
    ]
    for task in m.tasks:
        if per_task[task]:
            lens = [e.length for e in ds.episodes if e.task == task]
            n_test = sum(1 for i in split.test if ds.episodes[i].task == task)
            lines.append(
                f"  {task:18s} {per_task[task]:4d} episodes ({n_test} test), {steps[task]:7d} steps, "
                f"length {min(lens)}-{max(lens)}, \"{m.instruction(task)}\""
            )
    lines += [
        f"statistics (train split, {st.num_frames} frames):",
        f"  taxel   mean {_vec(st.taxel_mean)}  std {_vec(st.taxel_std)}",
        f"  action  mean {_vec(st.action_mean)}  std {_vec(st.action_std)}",
        f"  proprio mean {_vec(st.proprio_mean)}  std {_vec(st.proprio_std)}",
    ]
    return "\n".join(lines)


def main(cfg: DictConfig) -> None:
    ds = DemoDataset(check_data_dir(cfg.data.dir))
    if cfg.verify:
        ds.verify()
    print(describe(ds))
    if cfg.verify:
        print("verify       every file's crc32 and finiteness checked: ok")
