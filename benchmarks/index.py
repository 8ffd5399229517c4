"""Write the index of ``benchmarks/results/``: ``README.md`` there and one per benchmark folder.

Every page is listed with its date, command and machine (read from its header lines) and whether it was
made with today's defaults. The verdict comes from two sources: the settings the page's command overrides
(``--config``/``--variants`` of the calibration, ``--settings`` of the init grid, the tip-prior flags),
compared with today's :class:`~surgcalib.calib.config.CalibConfig`, ``InitConfig`` and ``PriorConfig``;
and :data:`CHANGES`, the default changes each part of the pipeline had, with the time from which pages
were made with them. A page whose benchmark touches no part listed there is "not determined".

Usage: ``python benchmarks/index.py [--root benchmarks/results]`` (rewrites the README files).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from surgcalib.calib.config import CalibConfig, InitConfig
from surgcalib.dataclass_io import flatten, to_dict
from surgcalib.io import atomic_write_text
from surgcalib.perception.prior import PriorConfig

ROOT = Path(__file__).resolve().parent / "results"
HEAD_LINES = 15

# (from, commit, what): a page dated at or after `from` was made with the change. `from` is when the
# first page made with it was run (pages are run before the commit that records them).
CHANGES: dict[str, list[tuple[str, str, str]]] = {
    "calibration": [
        ("2026-12-23 21:51", "2ed89b4", "hand-eye relative IoU frame rule and held-out selection"),
        ("2026-12-23 22:01", "889901f", "hand-eye depth scale"),
        ("2026-12-23 22:15", "b7e8c32", "hand-eye rotation fit over every shaft axis"),
        ("2026-12-23 22:28", "b6865e9", "depth scale applied at 3 standard deviations from 1"),
        ("2026-12-24 00:32", "c9dafb6", "views auto: the right view refines the pose where the recording has one"),
        ("2026-12-24 03:38", "9b8259a", "hand-eye: frame axes only where the points alone are not well posed"),
        ("2026-12-24 04:09", "546cffe", "stereo.phase1 off: the right view in phase 2 and the read-out only"),
        ("2026-12-24 12:44", "fbb9ed2", "held-out selection: the gain's standard error over the folds, Student's t"),
        ("2026-12-24 13:16", "e3d0b4c", "held-out selection: the score in both views where the right keypoints are given"),
    ],
    "detector": [
        ("2026-12-19 23:27", "c76ecda", "wider deep stages of the network and the tip refiner"),
        ("2026-12-23 13:20", "44c3fc1", "tip refiner splits two merged tips (split_merged)"),
    ],
    "prior": [
        ("2026-12-22 05:06", "450fa35", "tip prior gate"),
        ("2026-12-22 05:20", "120990b", "prior shifted onto the detected tips first"),
        ("2026-12-23 12:55", "16287fd", "merged tips placed either side of the peak (merge)"),
    ],
    "init": [
        ("2026-12-13 12:56", "3678d7f", "insertion correction from 100 calibrated frames"),
        ("2026-12-24 03:09", "b0db357", "scale-free PnP and refinement gates (inlier_mm, median + k MAD)"),
        ("2026-12-24 03:42", "cf9c9ab", "jaw length only where the per-frame refinements confirm it"),
        ("2026-12-24 05:59", "276779f", "stereo depth scale: the initialisation's depth from the triangulated labels"),
        ("2026-12-24 17:41", "ad90d4f", "the initial shafts turned onto the masks' shafts in the image"),
    ],
    "lag": [
        ("2026-12-24 00:37", "7c36729", "lag confidence: margins and the minimum's interval in the recording's own noise"),
        ("2026-12-24 12:54", "4cb15e2", "benchmarks apply the estimated lag as `lag --write` writes it, confident or not"),
    ],
    "uncertainty": [
        ("2026-12-24 03:37", "1975a88", "uncertainty: bootstrap x 1.5 plus the excess spread of 3 segments' own fits"),
        ("2026-12-24 08:59", "4e185c3", "uncertainty: bootstrap x 1.5 plus an error every frame shares (1 mm offset, "
                                        "0.1 mm warp, 3 deg axes), no segments' term"),
    ],
    "check": [
        ("2026-12-24 10:32", "ee07831", "check: the left view's mean also tested against the band's pose model (limit 5)"),
        ("2026-12-24 19:44", "453f718", "check: the offsets at the poses and the disparity also tested together (chi-square, 1e-3)"),
    ],
}
# The parts of the pipeline whose defaults a benchmark's figures depend on.
PARTS: dict[str, tuple[str, ...]] = {
    "calib": ("calibration", "init"),
    "robustness": ("calibration", "init", "lag"),
    "stereo": ("calibration", "init", "lag"),
    "uncertainty": ("calibration", "init", "uncertainty"),
    "init_compare": ("init",),
    "perception": ("detector",),
    "perception_e2e": ("detector", "calibration", "init"),
    "perception_prior": ("detector", "prior", "calibration", "init"),
    "lag": ("lag",),
    "check": ("check",),
}
# Calibration overrides that only shorten a run or set its resources (a reduced budget, not another method).
BUDGET = {"phase1.epochs", "phase1.steps", "phase2.max_iters", "phase2.patience", "render_size", "threads"}
PRIOR_FLAGS = {"--sigma": "sigma", "--sigma-rel": "sigma_rel", "--gate": "gate", "--merge": "merge"}
# Flags of an experiment rather than a setting (their neutral value; None: a bare switch).
EXPERIMENT_FLAGS = {"--move-mm": 0.0, "--turn-deg": 0.0, "--no-place": None, "--epochs": None, "--frame-step": None}
LOG_RUNS = 6  # a page with more distinct commands is a log of several runs, judged page by page
DATE = re.compile(r"(20\d\d-\d\d-\d\d)(?:[ T](\d\d:\d\d))?")
COMMAND = re.compile(r"Command[^:`]*:\s*`([^`]+)`")


@dataclass
class Page:
    path: Path
    title: str
    date: str
    command: str
    machine: str
    status: str


def dotted(key: str, today: dict[str, object]) -> str | None:
    """Today's dotted name of a config key written flat (``init_rounds``) or nested (``init.rounds``)."""
    if key in today:
        return key
    head, _, rest = key.partition("_")
    return f"{head}.{rest}" if f"{head}.{rest}" in today else None


def json_after(command: str, flag: str) -> dict:
    """The JSON object following ``flag`` in a page's command (``{}`` when absent or unreadable)."""
    start = command.find(flag + " {")
    if start < 0:
        return {}
    i, depth = start + len(flag) + 1, 0
    for j in range(i, len(command)):
        depth += {"{": 1, "}": -1}.get(command[j], 0)
        if depth == 0:
            try:
                return json.loads(command[i:j + 1])
            except json.JSONDecodeError:
                return {}
    return {}


def override_issues(over: dict, today: dict[str, object], section: str = "") -> list[str]:
    """The overrides that are not today's defaults (budget keys excepted)."""
    issues = []
    for key, value in flatten(over).items():
        name = dotted(section + key, today)
        if name is None:
            issues.append(f"{section}{key} (option removed)")
        elif name not in BUDGET and _norm(value) != _norm(today[name]):
            issues.append(f"{name}={value} (today {today[name]})")
    return issues


def _norm(v: object) -> object:
    return list(v) if isinstance(v, tuple) else v


def calib_issues(command: str) -> list[str]:
    today = flatten(to_dict(CalibConfig()))
    issues = override_issues(json_after(command, "--config"), today)
    for name, over in json_after(command, "--variants").items():
        found = override_issues(over, today)
        issues += [f"variant '{name}': " + "; ".join(found)] if found else []
    return issues


def grid_issues(command: str) -> list[str] | None:
    """The init-grid settings a page ran that are not today's ``InitConfig`` (None: GRID unreadable)."""
    if "--grid" not in command:
        return []
    m = re.search(r"--settings (.+?) --(?:out|work)\b", command)
    grid = _init_grid()
    if grid is None:
        return None
    names = m.group(1).split(";") if m else list(grid)
    today = {f"init.{k}": v for k, v in to_dict(InitConfig()).items()}
    issues = []
    for name in names:
        found = override_issues(grid.get(name, {}), today, "init.") if name in grid else ["no longer in GRID (removed)"]
        issues += [f"setting '{name}': " + "; ".join(found)] if found else []
    return issues


def _init_grid() -> dict[str, dict] | None:
    """``GRID`` of ``benchmarks/init_compare.py`` (None when that script does not import)."""
    spec = importlib.util.spec_from_file_location("init_compare", Path(__file__).parent / "init_compare.py")
    mod = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(mod)
    except (ImportError, AttributeError) as exc:  # the index is still written, these pages undetermined
        print(f"init_compare.py does not import ({exc}); its grid pages are 'not determined'", file=sys.stderr)
        return None
    return mod.GRID


def flag_issues(command: str) -> list[str]:
    issues = []
    for flag, attr in PRIOR_FLAGS.items():
        m = re.search(re.escape(flag) + r" (\S+)", command)
        if m and float(m.group(1)) != getattr(PriorConfig, attr):
            issues.append(f"{flag} {m.group(1)} (today {getattr(PriorConfig, attr)})")
    for flag, neutral in EXPERIMENT_FLAGS.items():
        m = re.search(re.escape(flag) + r"(?: (\S+))?", command)
        if m and (neutral is None or float(m.group(1)) != neutral):
            issues.append(f"experiment {m.group(0)}")
    m = re.search(r"--config (?!\{)(\S+)", command)
    return issues + ([f"training config {m.group(1)}"] if m else [])


def command_issues(bench: str, command: str) -> list[str] | None:
    """The settings of a page's command that are not today's defaults (None: cannot tell)."""
    command = command.replace("'{", "{").replace("}'", "}")  # a shell-quoted JSON argument
    if bench == "init_compare":
        return grid_issues(command)
    issues = calib_issues(command) if "--config {" in command or "--variants {" in command else []
    return issues + flag_issues(command)


def changes_after(parts: tuple[str, ...], date: str) -> list[str] | None:
    """The default changes of ``parts`` a page of ``date`` predates (None: a day-only date on a change day)."""
    later, same_day = [], False
    for part in parts:
        for when, commit, what in CHANGES[part]:
            if len(date) == 10 and when.startswith(date):
                same_day = True
            elif date < when:
                later.append(f"{what} ({commit})")
    return None if same_day and not later else later


def verdict(bench: str, date: str, command: str) -> str:
    """'current defaults', 'superseded: ...' or 'not determined[: why]' for one page."""
    parts = PARTS.get(bench)
    if not parts:
        return "not determined"
    if not date or not command:
        return "not determined: no date or command in the page's header"
    issues = command_issues(bench, command)
    later = changes_after(parts, date)
    if issues is None or later is None:
        return "not determined: " + ("its settings cannot be read" if issues is None else
                                     "dated by day only, on a day a default changed")
    if not issues and not later:
        return "current defaults"
    why = [f"settings: {'; '.join(issues)}"] if issues else []
    why += [f"made before: {'; '.join(later)}"] if later else []
    return "superseded (" + " / ".join(why) + ")"


def header(text: str) -> tuple[str, str, str, str]:
    """Title, date (``YYYY-MM-DD[ HH:MM]``), command and machine from a page's first lines."""
    lines = text.splitlines()
    title = next((ln.lstrip("# ").strip() for ln in lines if ln.startswith("#")), "")
    head = "\n".join(lines[:HEAD_LINES])
    m = DATE.search(head)
    date = " ".join(g for g in m.groups() if g) if m else ""
    c = COMMAND.search(head) or COMMAND.search(text)
    return title, date, c.group(1).strip() if c else "", machine(lines[:HEAD_LINES])


def machine(lines: list[str]) -> str:
    """The machine clause of the header: the ``Machine:`` line, else the first clause naming a CPU/GPU."""
    for ln in lines:
        if "Machine" in ln:
            text = ln.split("Machine", 1)[1].lstrip(" :(nice0)")
            return re.split(r";|\. |\(", text)[0].strip().rstrip(",") or text.strip()
    for ln in lines:
        for clause in ln.split(";"):
            if "CPU" in clause or "GPU" in clause:
                return clause.strip(" -").split(" (")[0]
    return ""


def read_page(path: Path, bench: str) -> Page:
    text = path.read_text(encoding="utf-8")
    title, date, command, mach = header(text)
    runs = len(set(COMMAND.findall(text)))
    if runs > LOG_RUNS:
        status = f"not determined: a log of {runs} runs, dated in its sections"
    else:
        status = verdict(bench, date, command)
        status += f"; judged by the first of its {runs} runs" if runs > 1 and "(" in status else ""
    return Page(path, title, date, command, mach, status)


def _cell(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ")


def table(pages: list[Page], base: Path) -> list[str]:
    rows = ["| Page | Date | Command | Machine | Defaults |", "|---|---|---|---|---|"]
    for p in pages:
        link = p.path.relative_to(base).as_posix()
        cmd = f"`{_cell(p.command)}`" if p.command else "not given"
        rows.append(f"| [{link}]({link}) | {p.date or 'not given'} | {cmd} | {_cell(p.machine) or 'not given'} "
                    f"| {_cell(p.status)} |")
    return rows


def folder_pages(folder: Path) -> list[Page]:
    return [read_page(p, folder.name) for p in sorted(folder.glob("*.md")) if p.name != "README.md"]


INTRO = (
    "Generated by `python benchmarks/index.py`; do not edit by hand. *Defaults* says whether a page was "
    "made with today's defaults: its command's settings against `CalibConfig`, `InitConfig` and "
    "`PriorConfig`, and its date against the default changes listed in `benchmarks/index.py` (CHANGES). "
    "Pages made before a change stay as the record of what was measured then."
)


def write_index(root: Path) -> list[Path]:
    """Write ``root/README.md`` and ``root/<bench>/README.md``; returns the files written."""
    folders = sorted(p for p in root.iterdir() if p.is_dir())
    top = ["# Benchmark results", "", INTRO, ""]
    written = []
    for folder in folders:
        pages = folder_pages(folder)
        if not pages:
            continue
        body = [f"# `benchmarks/{folder.name}.py` results", "", INTRO, "", *table(pages, folder), ""]
        written.append(atomic_write_text(folder / "README.md", "\n".join(body)))
        current = sum(p.status == "current defaults" for p in pages)
        top += [f"## [{folder.name}]({folder.name}/README.md): {len(pages)} pages, {current} with today's defaults",
                "", *table(pages, root), ""]
    written.append(atomic_write_text(root / "README.md", "\n".join(top)))
    return written


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, default=ROOT, help="the results folder")
    args = ap.parse_args()
    for path in write_index(args.root):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
