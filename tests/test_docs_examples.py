"""The Python examples of README.md and docs/*.md run as written.

Every ```python block of those files is listed in ``EXAMPLES`` (a new block without an entry
fails the test, so an example cannot go unchecked). A block runs in a temporary folder, with a
prelude that defines the names it takes from its context (``dataset``, ``other_map``, a
network's ``logits``...) and with textual substitutions where it names data the repository
does not ship or work too large for a test (the 471-frame drive becomes a 12-frame one, a
Dask cluster the in-process build); a substitution that no longer matches the block fails the
test, so the table follows the docs. README's blocks run in order in one namespace, as a reader
runs them; each block of docs/ runs on its own. Some blocks also have their comments' claims
checked (``# [[2, -1]]``).
"""

from __future__ import annotations

import importlib.util
import math
import os
import re
import shlex
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from simulation_support import small_config

ROOT = Path(__file__).resolve().parents[1]
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)\s*$")

Namespace = dict[str, Any]


@dataclass(frozen=True)
class Block:
    """A fenced ```python block: its file, the line of its opening fence, its code."""

    path: Path
    line: int
    code: str

    @property
    def first_line(self) -> str:
        return next(line for line in self.code.splitlines() if line.strip())

    @property
    def where(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def python_blocks(path: Path) -> list[Block]:
    blocks: list[Block] = []
    language: str | None = None
    start, lines = 0, []
    for number, text in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        fence = FENCE.match(text)
        if language is None and fence:
            language, start, lines = fence.group(1), number, []
        elif language is not None and text.startswith("```"):
            if language == "python":
                blocks.append(Block(path, start, "\n".join(lines) + "\n"))
            language = None
        elif language is not None:
            lines.append(text)
    return blocks


@dataclass(frozen=True)
class Example:
    """How to run one block: found by its file and its first line."""

    file: str
    first_line: str
    replace: tuple[tuple[str, str], ...] = ()
    needs: tuple[str, ...] = ()
    prelude: Callable[[Namespace, Path], None] | None = None
    check: Callable[[Namespace], None] | None = None
    main: bool = False  # run with __name__ == "__main__" (the block guards its work with it)


# ---- preludes: the names a block takes from its context ---------------------------------


def _drive(frames: int = 12, seed: int = 0) -> Any:
    from uplam.simulation import SyntheticDrive

    return SyntheticDrive(small_config(seed=seed, frames=frames))


def _built_map(dataset: Any) -> Any:
    from uplam.data import iter_frames
    from uplam.mapping import MapBuilder

    builder = MapBuilder()
    for frame in iter_frames(dataset):
        builder.integrate(frame)
    return builder.final_map()


def _readme_dataset(ns: Namespace, cwd: Path) -> None:
    ns["dataset"] = _drive()
    # a map of other frames, to merge: another (tiny) drive's, in another part of its town
    ns["other_map"] = _built_map(_drive(frames=2))


def _readme_saved_map(ns: Namespace, cwd: Path) -> None:
    # what the `uplam map drive --out maps/drive` line above the block writes
    (cwd / "maps" / "drive").mkdir(parents=True)
    ns["m"].save(cwd / "maps" / "drive" / "map.npz")


def _readme_checkpoint(ns: Namespace, cwd: Path) -> None:
    ns["rgb_uint8_hw3"] = np.zeros((32, 48, 3), np.uint8)
    _tiny_checkpoint(cwd / "best.safetensors")


def _readme_logits(ns: Namespace, cwd: Path) -> None:
    ns["logits_chw"] = np.random.default_rng(0).normal(size=(20, 16, 24)).astype(np.float32)


def _tiny_checkpoint(path: Path) -> None:
    import torch

    import uplam
    from uplam.classes import PAPER_TAXONOMY
    from uplam.perception.checkpoint import CheckpointMeta, save_checkpoint
    from uplam.perception.model import EvidentialPanopticNet

    cfg = uplam.load_config(
        None,
        [
            "training.network.base_width=8",
            "training.network.max_width=16",
            "training.network.num_stages=3",
            "training.network.decoder_width=16",
            "training.network.head_width=8",
        ],
    )
    torch.manual_seed(0)
    model = EvidentialPanopticNet(PAPER_TAXONOMY.num_classes, cfg.training.network)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(path, model, CheckpointMeta.from_training(PAPER_TAXONOMY, cfg.training))


def _own_drive(ns: Namespace, cwd: Path) -> None:
    drive = _drive(frames=3)
    frames = [drive[i] for i in range(len(drive))]
    ns.update(
        poses=drive.gt_poses,
        scans=[f.points for f in frames],
        times=[f.timestamp for f in frames],
        calib=frames[0].calibration,
        images=[f.images["front"] for f in frames],
    )


def _map_file(ns: Namespace, cwd: Path) -> None:
    _built_map(_drive(frames=3)).save(cwd / "map.npz")


def _mapping_doc(ns: Namespace, cwd: Path) -> None:
    from uplam.data import iter_frames

    ns.update(config=None, iter_frames=iter_frames, dataset=_drive(frames=4))
    ns["other"] = _built_map(_drive(frames=2))


def _monday_map(ns: Namespace, cwd: Path) -> None:
    (cwd / "maps" / "monday").mkdir(parents=True)
    _built_map(_drive(frames=2)).save(cwd / "maps" / "monday" / "map.npz")
    ns.update(cfg=None, new_drive=_drive(frames=3, seed=1))


def _check_tuesday(ns: Namespace) -> None:
    from uplam.mapping import PanopticMap

    merged = PanopticMap.load("tuesday.npz")
    assert merged.num_cells > ns["old"].num_cells


def _online_stream(ns: Namespace, cwd: Path) -> None:
    from uplam.localization import planar_increments

    drive = _drive(frames=6)
    _built_map(drive).save(cwd / "map.npz")
    deltas = [None, *planar_increments(drive.gt_poses)]
    ns["stream"] = [(drive[i], deltas[i]) for i in range(len(drive))]
    pose = drive.gt_poses[0]
    ns["first_guess"] = (pose[0, 3], pose[1, 3], float(np.arctan2(pose[1, 0], pose[0, 0])))
    ns["truth"] = drive.gt_poses


def _check_online(ns: Namespace) -> None:
    # six frames of the map's own drive, exact odometry: the filter stays on the road
    last = ns["truth"][-1]
    assert np.hypot(ns["estimate"].x - last[0, 3], ns["estimate"].y - last[1, 3]) < 1.0


def _trained_checkpoint(ns: Namespace, cwd: Path) -> None:
    _tiny_checkpoint(cwd / "results" / "latest" / "checkpoints" / "best.safetensors")
    ns["rgb0"] = np.zeros((32, 48, 3), np.uint8)
    ns["rgb1"] = np.full((32, 48, 3), 200, np.uint8)


def _my_network(ns: Namespace, cwd: Path) -> None:
    rng = np.random.default_rng(0)
    ns["image"] = np.zeros((16, 24, 3), np.uint8)
    ns["my_network"] = lambda image: rng.normal(size=(20, *image.shape[:2])).astype(np.float32)


def _scaling_drives(ns: Namespace, cwd: Path) -> None:
    from uplam.datasets.folder import write_drive

    # two recordings (a copy of one drive would be refused as the same drive twice)
    for seed, name in enumerate(("d1", "d2")):
        write_drive(_drive(frames=2, seed=seed), cwd / name)


# ---- checks of the blocks' comments -----------------------------------------------------


def _check_api_basics(ns: Namespace) -> None:
    assert ns["cells"].tolist() == [[2, -1]]
    np.testing.assert_allclose(ns["moved"], [[0.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(ns["per"].uncertainty, 4 / (4 * (1 + math.log(2))), rtol=1e-6)


def _check_own_map(ns: Namespace) -> None:
    assert ns["m"].num_cells > 0 and (Path.cwd() / "map.npz").is_file()
    assert ns["merged"].num_cells >= ns["m"].num_cells


def _check_scores(ns: Namespace) -> None:
    scores = ns["scores"].to_dict()
    assert 0.0 <= scores["miou"] <= 100.0 and 0.0 <= scores["uece"] <= 100.0


def _check_localization(ns: Namespace) -> None:
    assert len(ns["runs"]) == 3 and len(ns["summaries"]) == 3


def _check_shapes_of_simulation(ns: Namespace) -> None:
    frame = ns["frame"]
    assert frame.points.ndim == 2 and frame.points.shape[1] == 4
    assert {"front"} <= set(frame.images) and {"front"} <= set(frame.perception)
    assert ns["poses"].shape[1:] == (4, 4)
    assert len(ns["ds"]) == len(ns["drive"])


def _check_store(ns: Namespace) -> None:
    assert (Path.cwd() / "city.zarr").is_dir()
    assert ns["layers"].classes.shape == (1024, 1024)


def _check_own_drive(ns: Namespace) -> None:
    from uplam.datasets.folder import FolderDataset

    assert len(FolderDataset("my_drive")) == 3


SMALL_DRIVE = ("SyntheticDrive(seed=0)", "SyntheticDrive(small_config(seed=0, frames=12))")
IN_PROCESS = ('scheduler="local",', "scheduler=None,")

EXAMPLES = [
    Example("README.md", "from pathlib import Path", needs=("rich",)),  # the quick demo, ~12 s
    Example("README.md", "import numpy as np", check=_check_api_basics),
    Example(
        "README.md",
        "from uplam.data import iter_frames",
        prelude=_readme_dataset,
        check=_check_own_map,
    ),
    Example("README.md", "from uplam.data import gt_map", check=_check_scores),
    Example(
        "README.md",
        "from uplam.simulation import SyntheticDrive",
        replace=(SMALL_DRIVE,),
        check=_check_shapes_of_simulation,
    ),
    Example(
        "README.md",
        "from uplam.localization import GlobalMap, Localizer, aggregate_over_seeds",
        prelude=_readme_saved_map,
        check=_check_localization,
    ),
    Example(
        "README.md",
        "from uplam.config import load_config",
        replace=(IN_PROCESS,),
        needs=("zarr",),
        prelude=_scaling_drives,
        check=_check_store,
        main=True,
    ),
    Example(
        "README.md",
        "from uplam.perception.inference import EvidentialSegmenter",
        replace=(("[rgb_uint8_hw3, ...]", "[rgb_uint8_hw3, rgb_uint8_hw3]"),),
        needs=("torch", "safetensors"),
        prelude=_readme_checkpoint,
    ),
    Example(
        "README.md",
        "from uplam.classes import PAPER_TAXONOMY",
        prelude=_readme_logits,
    ),
    Example(
        "docs/dataset-format.md",
        "import numpy as np",
        prelude=_own_drive,
        check=_check_own_drive,
    ),
    Example("docs/localization.md", "import uplam", prelude=_online_stream, check=_check_online),
    Example("docs/map-format.md", "import json, zipfile, numpy as np", prelude=_map_file),
    Example(
        "docs/mapping.md", "from uplam.mapping import MapBuilder, PanopticMap", prelude=_mapping_doc
    ),
    Example(
        "docs/mapping.md",
        "from uplam.data import iter_frames",
        prelude=_monday_map,
        check=_check_tuesday,
    ),
    Example(
        "docs/perception-network.md",
        "from uplam.perception.inference import EvidentialSegmenter",
        replace=(('"cuda")', '"cpu")'),),
        needs=("torch", "safetensors"),
        prelude=_trained_checkpoint,
    ),
    Example("docs/real-data.md", "import numpy as np", prelude=_my_network),
    Example(
        "docs/scaling.md",
        "from uplam.config import load_config",
        replace=(
            IN_PROCESS,
            ('"/data/d1"', '"d1"'),
            ('"/data/d2"', '"d2"'),
            ("workers=8, ", ""),
        ),
        needs=("zarr",),
        prelude=_scaling_drives,
        check=_check_store,
        main=True,
    ),
    Example(
        "docs/simulation.md",
        "from uplam.simulation import SyntheticDrive",
        replace=(SMALL_DRIVE,),
    ),
]


def _all_blocks() -> list[Block]:
    return [b for path in DOC_FILES for b in python_blocks(path)]


def _example_of(block: Block) -> Example | None:
    name = str(block.path.relative_to(ROOT))
    matches = [e for e in EXAMPLES if e.file == name and e.first_line == block.first_line]
    return matches[0] if len(matches) == 1 else None


def _code_to_run(block: Block, example: Example) -> str:
    code = block.code
    for old, new in example.replace:
        assert old in code, f"{block.where}: the substitution {old!r} no longer matches the block"
        code = code.replace(old, new)
    return code


def _missing(example: Example) -> list[str]:
    return [m for m in example.needs if importlib.util.find_spec(m) is None]


@pytest.fixture
def in_tmp(tmp_path: Path) -> Iterator[Path]:
    old = Path.cwd()
    os.chdir(tmp_path)
    try:
        yield tmp_path
    finally:
        os.chdir(old)


def _run(block: Block, example: Example, ns: Namespace, cwd: Path) -> None:
    if example.prelude is not None:
        example.prelude(ns, cwd)
    ns["__name__"] = "__main__" if example.main else "docs_example"
    ns.setdefault("small_config", small_config)
    code = compile(_code_to_run(block, example), block.where, "exec")
    exec(code, ns)  # the docs' own example code
    if example.check is not None:
        example.check(ns)


def test_every_python_block_of_the_docs_has_an_entry() -> None:
    blocks = _all_blocks()
    assert blocks, "no ```python blocks found"
    unlisted = [b.where for b in blocks if _example_of(b) is None]
    assert not unlisted, f"add these examples to EXAMPLES in {Path(__file__).name}: {unlisted}"
    used = {_example_of(b) for b in blocks}
    stale = [(e.file, e.first_line) for e in EXAMPLES if e not in used]
    assert not stale, f"entries of EXAMPLES without a block in the docs: {stale}"


def test_readme_examples_run_in_order(in_tmp: Path) -> None:
    ns: Namespace = {}
    skipped = []
    for block in python_blocks(ROOT / "README.md"):
        example = _example_of(block)
        assert example is not None, block.where
        missing = _missing(example)
        if missing:
            skipped.append(f"{block.where} (needs {', '.join(missing)})")
            continue
        _run(block, example, ns, in_tmp)
    if skipped:
        pytest.skip(f"ran the others; not installed for: {'; '.join(skipped)}")


DOCS_BLOCKS = [b for b in _all_blocks() if b.path.parent == ROOT / "docs"]


@pytest.mark.parametrize("block", DOCS_BLOCKS, ids=[b.where for b in DOCS_BLOCKS])
def test_docs_example_runs(block: Block, in_tmp: Path) -> None:
    example = _example_of(block)
    assert example is not None, block.where
    missing = _missing(example)
    if missing:
        pytest.skip(f"{block.where} needs {', '.join(missing)}, not installed")
    _run(block, example, {}, in_tmp)


# ---- command lines: every `uplam ...` line of the docs names real commands and options ----


@dataclass(frozen=True)
class CommandLine:
    where: str
    language: str
    words: tuple[str, ...]  # after "uplam"

    @property
    def synopsis(self) -> bool:
        """A usage line (``[--seeds S]``, ``NAME``): only its option names are real."""
        return self.language != "bash" or any(w.startswith("[") for w in self.words)


def _command_lines(path: Path) -> list[CommandLine]:
    """`uplam ...` lines of every fenced block (continuation lines joined, comments cut)."""
    found: list[CommandLine] = []
    language: str | None = None
    pending, start = "", 0
    for number, text in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        fence = FENCE.match(text)
        if language is None:
            if fence:
                language = fence.group(1)
            continue
        if text.startswith("```"):
            language = None
            continue
        if language == "python":
            continue
        line = text.split(" #", 1)[0].rstrip()
        if not pending:
            start = number
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        line, pending = pending + line, ""
        for segment in re.split(r"&&|;", line):
            try:
                words = shlex.split(segment)
            except ValueError:  # a synopsis with an unpaired quote
                words = segment.split()
            if words and words[0].rsplit("/", 1)[-1] == "uplam":
                found.append(
                    CommandLine(f"{path.relative_to(ROOT)}:{start}", language, tuple(words[1:]))
                )
    return found


ALL_COMMAND_LINES = [c for path in DOC_FILES for c in _command_lines(path)]


def _click_group() -> Any:
    import typer

    from uplam.cli import app

    return typer.main.get_command(app)


def test_the_docs_show_command_lines() -> None:
    assert len(ALL_COMMAND_LINES) >= 40, ALL_COMMAND_LINES
    assert {c.words[0] for c in ALL_COMMAND_LINES} >= {"demo", "map", "localize", "simulate"}


def test_command_lines_of_the_docs_use_real_commands_and_options() -> None:
    from uplam import load_config
    from uplam.data.registry import DataloaderRegistry

    group = _click_group()
    loaders = set(DataloaderRegistry.default().names())
    problems = []
    for line in ALL_COMMAND_LINES:
        words = [w.strip("[]") for w in line.words] if line.synopsis else list(line.words)
        command = group  # typer's (vendored) click objects: a group has .commands
        while hasattr(command, "commands") and words and not words[0].startswith("-"):
            sub = command.commands.get(words[0])
            if sub is None:
                problems.append(f"{line.where}: no command {words[0]!r}")
                break
            command, words = sub, words[1:]
        if hasattr(command, "commands") and command is not group:
            problems.append(f"{line.where}: {command.name} needs a subcommand")
            continue
        options = {o for p in command.params for o in (*p.opts, *p.secondary_opts)}
        options |= {"--help"} | ({"--version"} if command is group else set())
        for i, word in enumerate(words):
            name = word.split("=", 1)[0]
            if name.startswith("-") and name not in options and name != "...":
                problems.append(f"{line.where}: {command.name} has no option {name}")
            value = words[i + 1] if i + 1 < len(words) else ""
            if not line.synopsis and name == "--set":
                try:
                    load_config(None, [value])
                except Exception as exc:  # the CLI's own error, shown in the failure
                    problems.append(f"{line.where}: --set {value}: {exc}")
            if not line.synopsis and name in ("--dataloader", "-d") and value not in loaders:
                problems.append(f"{line.where}: no dataloader {value!r} ({sorted(loaders)})")
    assert not problems, "\n".join(problems)
