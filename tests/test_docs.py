"""Every fenced code block of README.md and docs/*.md runs here, so a doc that drifts from the code fails.

Each block is one test, ``<doc>:<n>`` for the doc's n-th block (``README.md:3``, ``docs/policy.md:1``);
``pytest tests/test_docs.py -rA`` prints the table of blocks and results. How to write a block that runs:

- The blocks of one doc run in order in one fresh folder, shared by that doc only, so a block may use
  what an earlier block of the same doc wrote (``data/bp``, ``runs/a``). The folder links the
  checkout's ``examples/``, ``benchmarks/``, ``tests/`` and ``pyproject.toml``, as a checkout has them.
- ```python: a whole script, run as ``python block.py``: its own imports, every name defined, concrete
  paths; a check the reader should trust can be an ``assert``.
- ```bash (```sh, ```console): commands run in order by ``bash -e``; a ``\\`` ends a continued line,
  ``#`` starts a comment. Write the real command with its real sizes: ``TINY`` below appends the
  tiny sizes to each ``retouch-rl <recipe>`` (Hydra's last override wins) and ``ARGS`` to other long
  commands. ``pip install`` lines are the one thing not run (the environment is installed).
  A first line ``# file: my_task.py`` saves the block under that name (a module later blocks
  import) before it runs.
- ```yaml: parsed by OmegaConf; a tactile layout (``fingers`` and ``patch_maps``) is also loaded.
  ```toml: parsed by tomllib (a ``pyproject.toml`` excerpt).
- ```text: an output sample, not run. A block without a language fails: say what it is.
- No placeholders (``<run>``, ``...``): a block that is not meant to run is output, so it is ```text.

A shell block that runs a recipe (collects, trains, evaluates, benchmarks: any recipe but the
instant ones in ``INSTANT``) takes tens of seconds even at the tiny sizes, so it runs under ``-m slow``,
and so does every later block of its doc (they may read what it wrote). The default run still checks
each of its ``retouch-rl`` commands, as the doc writes them, the way the CLI does before a run
(``retouch_rl.cli.check_command``: the recipe, its flags, every override and sweep value composed).
"""
from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from omegaconf import OmegaConf

REPO = Path(__file__).resolve().parents[1]
DOCS = ["README.md", *sorted(p.relative_to(REPO).as_posix() for p in (REPO / "docs").glob("*.md"))]
CHECKOUT_LINKS = ("examples", "benchmarks", "tests", "pyproject.toml")
BLOCK_TIMEOUT_S = 300

# Tiny sizes appended to each `retouch-rl <recipe>` command of a doc: 2 episodes per task (one is held
# out for testing), 32 px images, the tiny model, 2 optimizer steps, one short rollout.
_TRAIN = "steps=2 batch_size=2 log_every=1 ckpt_every=2 eval_every=2 eval_batches=1 model=tiny model.image_size=32"
TINY = {
    "collect": "episodes=2 image_size=32 workers=1",
    "quickstart": "preset=tiny optim_preset=tiny image_size=32 episodes=2 tpe_steps=10 train_steps=10 "
                  "rollouts=1 max_steps=50 videos=0 collect_workers=1",
    "pretrain-tpe": _TRAIN,
    "train": _TRAIN,
    "evaluate": "rollouts=1 max_steps=150 videos=0",  # a scripted expert's press takes about 100 steps
    "learning-curve": "rollouts=1 max_steps=50 workers=1 image_size=32",
    "touch-audit": "tasks=ButtonPress settings=standard seeds=1 vision=false workers=1",
    "dataset-plot": "episodes_per_task=1",
    "run-robot": "seconds=2",
    "benchmark": "methods=[full] tasks=[ButtonPress] suite.ci_seeds=[0] suite.probes=[zero_taxels] workers=1",
    "dagger": "rounds=1 episodes_per_round=1 max_steps=40 steps_per_round=2 batch_size=2 log_every=1 eval.rollouts=1 "
              "collector=single workers=1 eval.latency=zero",
}
# How a command runs, when it says so itself, is what it shows: its own `collector=`/`workers=` stay.
OWN_WINS = ("collector", "workers")
# Other commands that would run for minutes: the test suite is collected, not run (it holds this test).
ARGS = {("python", "-m", "pytest"): "--collect-only"}
NOT_RUN = ("pip install",)
SHELLS, TEXT, YAML, TOML = {"bash", "sh", "console", "shell"}, {"text"}, {"yaml", "yml"}, {"toml"}
FILE_LINE = re.compile(r"^# file: (?P<name>[\w./-]+)\n")  # a python block saved under this name
FENCE = re.compile(r"^(?P<indent> *)(?P<fence>`{3,}|~{3,})\s*(?P<lang>[^\s`]*)")


@dataclass(frozen=True)
class Block:
    doc: str
    index: int  # 1-based, per doc
    line: int  # the opening fence's line
    lang: str
    text: str

    @property
    def id(self) -> str:
        return f"{self.doc}:{self.index}"


def fenced_blocks(doc: str) -> list[Block]:
    """The fenced code blocks of ``doc`` (a path relative to the checkout), in order."""
    lines, blocks, i = (REPO / doc).read_text().splitlines(), [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if m is None:
            i += 1
            continue
        indent, fence = len(m["indent"]), m["fence"]
        end = next((j for j in range(i + 1, len(lines)) if lines[j].strip().startswith(fence)
                    and not lines[j].strip().strip(fence[0])), None)
        if end is None:
            raise ValueError(f"{doc}:{i + 1}: code fence {fence} is never closed")
        body = "\n".join(re.sub(f"^ {{0,{indent}}}", "", line) for line in lines[i + 1:end])  # a list item's indent
        blocks.append(Block(doc, len(blocks) + 1, i + 1, m["lang"].lower(), body + "\n"))
        i = end + 1
    return blocks


def indented_code_lines(doc: str) -> list[int]:
    """Lines that open an indented (unfenced) code block: 4+ spaces after a blank line that follows
    a paragraph, not a list item, outside fences. Such a block would escape this test."""
    lines, found, fenced, last = (REPO / doc).read_text().splitlines(), [], None, ""
    for n, line in enumerate(lines, 1):
        m = FENCE.match(line)
        if fenced is None and m is not None:
            fenced = m["fence"]
        elif fenced is not None:
            fenced = None if line.strip().startswith(fenced) and not line.strip().strip(fenced[0]) else fenced
        elif line.strip():
            in_list = re.match(r"^\s*([-*+]|\d+[.)])\s", last) or last.startswith(" ")
            if line.startswith("    ") and lines[n - 2].strip() == "" and not in_list:
                found.append(n)
            last = line
    return found


BLOCKS = [b for doc in DOCS for b in fenced_blocks(doc)]
# Recipes that only read or print (a config, a layout, a dataset's summary): a block of them runs by default.
INSTANT = {"layout-info", "model-info", "dataset-info"}


# ---- shell lines ---------------------------------------------------------------------------------
def logical_lines(text: str) -> list[str]:
    """The block's commands: ``\\``-continued lines joined, a ``$ `` prompt dropped."""
    out, pending = [], ""
    for raw in text.splitlines():
        line = pending + raw
        if line.rstrip().endswith("\\"):
            pending = line.rstrip()[:-1] + " "
            continue
        pending = ""
        out.append(line[2:] if line.startswith("$ ") else line)
    return out


def split_comment(line: str) -> tuple[str, str]:
    """``(code, comment)``: the comment starts at a ``#`` that begins a word outside quotes."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip(), line[i:]
    return line.rstrip(), ""


def tiny_command(code: str) -> str:
    """``code`` with the tiny sizes of its recipe (``TINY``) or command (``ARGS``) appended."""
    words = shlex.split(code)
    if "retouch-rl" in words:
        recipe = next((w for w in words[words.index("retouch-rl") + 1:] if not w.startswith("-")), None)
        own = {w.split("=", 1)[0] for w in words if "=" in w}
        extra = " ".join(o for o in TINY.get((recipe or "").replace("_", "-"), "").split()
                         if not (o.split("=", 1)[0] in OWN_WINS and o.split("=", 1)[0] in own))
    else:
        extra = next((args for prefix, args in ARGS.items() if tuple(words[:len(prefix)]) == prefix), "")
    return f"{code} {extra}".rstrip()


def shell_script(text: str) -> str:
    lines = []
    for line in logical_lines(text):
        code, _ = split_comment(line.strip())
        if not code:
            continue
        if code.startswith(NOT_RUN):
            lines.append(f": not run, the environment is installed: {shlex.quote(code)}")
            continue
        lines.append(tiny_command(code))
    return "\n".join(lines) + "\n"


def recipe_commands(block: Block) -> list[tuple[str, list[str]]]:
    """``(recipe, arguments)`` of each ``retouch-rl <recipe>`` command of a shell block, as written
    (without the tiny sizes); ``retouch-rl --help`` names no recipe and is left out."""
    found = []
    for line in logical_lines(block.text) if block.lang in SHELLS else []:
        words = shlex.split(split_comment(line.strip())[0])
        if "retouch-rl" not in words or " ".join(words).startswith(NOT_RUN):
            continue
        rest = [w for w in words[words.index("retouch-rl") + 1:] if w != "&"]
        if rest and not rest[0].startswith("-"):
            found.append((rest[0].replace("_", "-"), rest[1:]))
    return found


def runs_a_recipe(block: Block) -> bool:
    return any(recipe not in INSTANT and not {"--help", "-h", "--cfg"} & set(args)
               for recipe, args in recipe_commands(block))


def slow_blocks(blocks: list[Block]) -> set[str]:
    """Ids of the blocks that run a recipe, and of every block after one in the same doc."""
    slow, reached = set(), set()
    for b in blocks:
        if b.doc in reached or runs_a_recipe(b):
            reached.add(b.doc)
            slow.add(b.id)
    return slow


SLOW = slow_blocks(BLOCKS)


# ---- running -------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def doc_folder(tmp_path_factory):
    """``doc_folder(doc)``: that doc's working folder, made once and shared by its blocks."""
    folders: dict[str, Path] = {}

    def get(doc: str) -> Path:
        if doc not in folders:
            folder = tmp_path_factory.mktemp(re.sub(r"\W", "_", doc))
            for name in CHECKOUT_LINKS:
                (folder / name).symlink_to(REPO / name)
            folders[doc] = folder
        return folders[doc]

    return get


def run(args: list[str], cwd: Path, block: Block, shown: str) -> None:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
           "MPLBACKEND": "Agg", "PYTHONUNBUFFERED": "1"}
    try:
        done = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=BLOCK_TIMEOUT_S)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"{block.doc}:{block.line}: block ran past {BLOCK_TIMEOUT_S} s\n{shown}\n{e.stdout or ''}{e.stderr or ''}")
    if done.returncode != 0:
        output = (done.stdout + done.stderr)[-6000:]
        pytest.fail(f"{block.doc}:{block.line}: exit status {done.returncode} in {cwd}\n--- ran:\n{shown}\n--- output:\n{output}")


def test_docs_have_no_unfenced_code():
    found = {doc: lines for doc in DOCS if (lines := indented_code_lines(doc))}
    assert not found, f"indented code blocks are not run by this test; fence them with a language: {found}"


def test_every_block_names_what_it_is():
    known = {"python"} | SHELLS | YAML | TOML | TEXT
    unknown = [f"{b.doc}:{b.line} {b.lang or '(none)'!r}" for b in BLOCKS if b.lang not in known]
    assert not unknown, f"code blocks without a known language (expected one of {sorted(known)}): {unknown}"


RUNNABLE = [b for b in BLOCKS if b.lang not in TEXT]  # text blocks are output samples


COMMANDS = [b for b in BLOCKS if recipe_commands(b)]


@pytest.mark.parametrize("block", COMMANDS, ids=[b.id for b in COMMANDS])
def test_doc_commands_pass_the_cli_checks(block: Block, tmp_path, monkeypatch):
    from retouch_rl.cli import UsageError, check_command

    monkeypatch.chdir(tmp_path)  # a check writes nothing; a run folder here would say otherwise
    for recipe, args in recipe_commands(block):
        try:
            check_command(recipe, args)
        except UsageError as err:
            pytest.fail(f"{block.doc}:{block.line}: retouch-rl {recipe} {' '.join(args)}\n{err}")
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("block", [pytest.param(b, id=b.id, marks=[pytest.mark.slow] if b.id in SLOW else [])
                                   for b in RUNNABLE])
def test_doc_block(block: Block, doc_folder):
    cwd = doc_folder(block.doc)
    name = f"block_{block.index:02d}"
    if block.lang == "python":
        saved = FILE_LINE.match(block.text)
        path = cwd / (saved["name"] if saved else f"{name}.py")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(block.text)
        run([sys.executable, str(path.relative_to(cwd))], cwd, block, block.text)
    elif block.lang in SHELLS:
        script = shell_script(block.text)
        (cwd / f"{name}.sh").write_text(script)
        run(["bash", "-e", f"{name}.sh"], cwd, block, script)
    elif block.lang in YAML:
        from retouch_rl.recipes.layout_info import load_layout

        config = OmegaConf.to_container(OmegaConf.create(block.text))
        if isinstance(config, dict) and {"fingers", "patch_maps"} <= set(config):
            (cwd / f"{name}.yaml").write_text(block.text)
            assert load_layout(str(cwd / f"{name}.yaml")).num_fingers == len(config["fingers"])
    elif block.lang in TOML:
        tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
        assert tomllib.loads(block.text)
    else:
        pytest.fail(f"{block.doc}:{block.line}: code block language {block.lang or '(none)'!r} (see test_every_block_names_what_it_is)")


def test_tiny_command_appends_the_recipe_sizes_after_the_doc_own():
    code, comment = split_comment("retouch-rl pretrain_tpe data.dir=d 'x=[a, b]'   # stage 1")
    assert comment == "# stage 1"
    assert tiny_command(code) == f"retouch-rl pretrain_tpe data.dir=d 'x=[a, b]' {_TRAIN}"
    assert tiny_command("python -m pytest -q") == "python -m pytest -q --collect-only"
    assert tiny_command("retouch-rl collect collector=multi_sync workers=2") == \
        "retouch-rl collect collector=multi_sync workers=2 episodes=2 image_size=32"
    assert tiny_command("retouch-rl collect") == f"retouch-rl collect {TINY['collect']}"
    script = shell_script("pip install -e .\nretouch-rl layout-info \\\n  layout=a.yaml  # a hand\n").splitlines()
    assert script[0].startswith(": not run") and shlex.split(script[1]) == ["retouch-rl", "layout-info", "layout=a.yaml"]


def test_a_recipe_run_makes_its_block_and_the_rest_of_its_doc_slow():
    def block(doc, index, text, lang="bash"):
        return Block(doc, index, index, lang, text)

    blocks = [block("a.md", 1, "retouch-rl layout-info layout=x.yaml\nretouch-rl train --help\n"),
              block("a.md", 2, "import retouch_rl\n", "python"),
              block("a.md", 3, "retouch-rl collect task=ButtonPress \\\n  episodes=2 &   # data\n"),
              block("a.md", 4, "print('reads data/')\n", "python"),
              block("b.md", 1, "retouch-rl --help\nretouch-rl model-info policy=rdp\n")]
    assert recipe_commands(blocks[2]) == [("collect", ["task=ButtonPress", "episodes=2"])]
    assert recipe_commands(blocks[4]) == [("model-info", ["policy=rdp"])]
    assert slow_blocks(blocks) == {"a.md:3", "a.md:4"}
