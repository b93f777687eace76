"""The methods of the paper's three tables, as (trained variant, execution schedule) pairs [SPEC 9].

A method names what is trained (a policy family of ``retouch-rl train policy=<family>`` and, for
ReTouch, a ``PolicyConfig`` variant) and how it is run (a multi-rate schedule). Methods that share a variant share its checkpoint: ``no_intra_chunk`` and
``nonblocking`` are the ``full`` checkpoint run differently, as the paper's ablations are.

``training`` is ``multi_task`` (one policy over every task of the suite, as the paper trains
ReTouch, its ablations, the pi baselines and Tactile-VLA) or ``per_task`` (one policy per task, as
it trains ViTacFormer and RDP).

The paper's numbers (real robot, SPEC 9) are printed beside ours; they are not targets the
simulator is tuned to.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Method:
    name: str
    variant: str
    schedule: str = "blocking"
    table: str = "main"  # main (ReTouch and the baselines) | ablation (its ablations) | execution (its schedules)
    training: str = "multi_task"  # multi_task | per_task
    policy: str = "retouch"  # the train recipe's family (recipes/train.FAMILIES)
    paper_standard: float | None = None  # the paper's macro average, standard setting, %
    paper_challenging: float | None = None  # ... over the challenging settings, %
    description: str = ""

    @property
    def trained(self) -> str:
        """The name of what is trained: the variant for ReTouch, else the family (train cells' names)."""
        return self.variant if self.policy == "retouch" else self.policy


REFERENCE = "full"  # the method the ablation deltas and the seed intervals are taken against

METHODS: dict[str, Method] = {m.name: m for m in (
    Method("full", "full", table="main", paper_standard=83.6, paper_challenging=73.1, description="ReTouch"),
    Method("pi0", "pi0", paper_standard=45.6, description="pi0: no touch"),
    Method("pi0_tactile", "pi0_tactile", paper_standard=43.8, description="pi0 + tactile: current frame in the state"),
    Method("tactile_vla", "tactile_vla", paper_standard=65.2, paper_challenging=35.0, description="Tactile-VLA"),
    Method("vitacformer", "full", schedule="temporal_ensemble", training="per_task", policy="vitacformer",
           paper_standard=33.1, paper_challenging=7.8,
           description="ViTacFormer: ACT-style, per task, ACT temporal ensembling (modules/vitacformer.py)"),
    Method("rdp", "full", training="per_task", policy="rdp", paper_standard=31.6, paper_challenging=10.0,
           description="RDP: slow-fast, per task, its own clock (collectors/rdp_execution.py)"),
    Method("no_intra_chunk", "full", schedule="no_intra_chunk", table="ablation", paper_standard=60.0,
           description="w/o intra-chunk refinement (the full checkpoint, one full pass per chunk)"),
    Method("fixed_latents", "fixed_latents", table="ablation", paper_standard=68.4,
           description="w/o tactile-prediction refinement (latents fixed at offset 0)"),
    Method("no_future_tactile", "no_future_tactile", table="ablation", paper_standard=67.6,
           description="w/o future tactile prediction"),
    Method("nonblocking", "full", schedule="nonblocking", table="ablation", paper_standard=75.8,
           description="non-blocking joint refinement (the full checkpoint, schedule only)"),
    Method("no_tpe", "no_tpe", table="ablation", paper_standard=69.1, description="w/o Tactile-Patch Encoder"),
    # The field's other answers to latency inside a chunk, on the same full checkpoint (issue 14;
    # docs/execution.md): evaluated on the suite's execution_settings/execution_tasks only.
    Method("temporal_ensemble", "full", schedule="temporal_ensemble", table="execution",
           description="ACT temporal ensembling (the full checkpoint)"),
    Method("rtc", "full", schedule="rtc", table="execution", description="Real-Time Chunking (the full checkpoint)"),
    Method("async_blend", "full", schedule="async_blend", table="execution",
           description="LeRobot async chunk blending (the full checkpoint)"),
)}

# The execution table's rows: ReTouch's own schedules, then the execution baselines.
EXECUTION_ROWS = ("full", "nonblocking", "no_intra_chunk", "temporal_ensemble", "rtc", "async_blend")

# The paper's ablation deltas from full, in percentage points (SPEC 9: 60.0 ... 69.1 against 83.6).
PAPER_ABLATION_DELTA = {m.name: round(m.paper_standard - 83.6, 1) for m in METHODS.values()
                        if m.table == "ablation" and m.paper_standard is not None}


def resolve_methods(names) -> list[Method]:
    """``"all"``, a comma string or a list -> methods, ``full`` always first (every table needs it)."""
    if names == "all" or names is None:
        chosen = list(METHODS)
    else:
        chosen = [n.strip() for n in (names.split(",") if isinstance(names, str) else names) if str(n).strip()]
    bad = [n for n in chosen if n not in METHODS]
    if bad or not chosen:
        raise ValueError(f"methods: unknown method(s) {bad or chosen}; valid: all, {', '.join(METHODS)}")
    return [METHODS[REFERENCE], *(METHODS[n] for n in dict.fromkeys(chosen) if n != REFERENCE)]


def baselines(methods: list[Method]) -> list[Method]:
    """The main table's methods other than ReTouch: the candidates for the strongest baseline."""
    return [m for m in methods if m.table == "main" and m.name != REFERENCE]
