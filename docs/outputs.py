"""Output shown in the README, made by running what the README shows (never typed by hand).

Every ```text block that follows a ``<!-- output: NAME -->`` marker in :data:`FILES` is the output
of the code block just above the marker (``shell``: of the ``$ command`` lines the block itself
starts with), produced by the function registered as NAME here. ``python docs/outputs.py --write`` reruns them and rewrites the blocks; ``--check`` (what
``tests/test_readme_outputs.py`` runs) exits 1 naming every block that differs from what the
commands print today.

Why a script and not copy-paste: a README example whose output drifted from what the code does
(the suite example once showed DS 57.9 where the command printed 79.0) misleads the very readers
it is for.
"""

from __future__ import annotations

import argparse
import functools
import re
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
#: The files whose output blocks are made here.
FILES = (README, ROOT / "docs" / "evaluate-your-model.md", ROOT / "docs" / "quickstart.md")
MARKER = re.compile(r"^<!-- output: ([a-z0-9-]+) -->$")
FENCE = re.compile(r"^```(\w*)$")
#: The suite table's columns the README shows (the full table is in summary.md).
SUITE_COLUMNS = ("cell", "episodes", "DS [95% CI]", "RC [95% CI]", "SR [95% CI]", "coll./1000 km [95% CI]", "IoU veh")


def _blocks(lines: list[str]) -> list[tuple[int, int, str]]:
    """(first line, end line (exclusive, the closing fence), language) of every fenced block."""
    out, start, lang = [], None, ""
    for i, line in enumerate(lines):
        m = FENCE.match(line)
        if m is None:
            continue
        if start is None:
            start, lang = i, m.group(1)
        else:
            out.append((start, i, lang))
            start = None
    return out


def _run(cmd: list[str]) -> str:
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"docs/outputs.py: {' '.join(cmd[1:3])} failed ({proc.returncode}): {proc.stderr.strip()[-500:]}")
    return proc.stdout


def closed_loop_episode(code: str, shown: str) -> str:
    """The README's gymnasium example, run as a script."""
    return _run([sys.executable, "-c", code])


def shell(code: str, shown: str) -> str:
    """``$ python -m ...`` lines at the top of the block, each followed by what it prints."""
    out = []
    for line in shown.splitlines():
        if line.startswith("$ python "):
            out += [line, _run([sys.executable, *line[len("$ python ") :].split()]).rstrip("\n")]
    return "\n".join(out) + "\n"


#: The main-job table's columns the quickstart shows (the full table is in summary.md).
MAIN_JOB_COLUMNS = (
    "model", "run", "frames", "vehicle", "veh 95% CI", "veh drop [95% CI]", "veh day", "veh rain",
    "veh night", "drivable_area", "map mIoU", "map classes",
)  # fmt: skip


@functools.lru_cache(maxsize=None)
def _job_stdout(command: str) -> tuple[str, str]:
    """What a job command prints when its ``--out`` (default runs/robustness) is a temporary
    folder, with that folder's path put back as the shown one; run once per command."""
    words = command.replace(".venv/bin/python", sys.executable).split()
    if "--out" not in words:
        words += ["--out", "runs/robustness"]
    shown_out = words[words.index("--out") + 1]
    with tempfile.TemporaryDirectory() as tmp:
        words[words.index("--out") + 1] = str(Path(tmp) / "out")
        return _run(words).replace(str(Path(tmp) / "out"), shown_out), shown_out


def main_job(command: str, shown: str) -> str:
    """The quickstart's main-job command: the weights line, the table cut to
    :data:`MAIN_JOB_COLUMNS` (the caption left out), the robustness lines and the 'wrote' line
    without its wall time (which varies from machine to machine)."""
    stdout, _ = _job_stdout(command)
    lines = stdout.splitlines()
    rule = next(i for i, line in enumerate(lines) if re.fullmatch(r"-+( +-+)*", line))
    spans = [m.span() for m in re.finditer(r"-+", lines[rule])]

    def cells(line: str) -> list[str]:
        return [line[a : (spans[k + 1][0] if k + 1 < len(spans) else len(line))].strip() for k, (a, _) in enumerate(spans)]

    cols = cells(lines[rule - 1])
    keep = [cols.index(c) for c in MAIN_JOB_COLUMNS]
    end = next(i for i in range(rule + 1, len(lines)) if not lines[i].strip())
    rows = [cells(line) for line in lines[rule + 1 : end]]
    widths = [max(len(MAIN_JOB_COLUMNS[j]), *(len(r[k]) for r in rows)) for j, k in enumerate(keep)]
    numeric = [c not in ("model", "run", "veh 95% CI", "veh drop [95% CI]") for c in MAIN_JOB_COLUMNS]

    def fmt(row: list[str]) -> str:
        return "  ".join(c.rjust(w) if n else c.ljust(w) for c, w, n in zip(row, widths, numeric, strict=True)).rstrip()

    table = [fmt(list(MAIN_JOB_COLUMNS)), "  ".join("-" * w for w in widths), *(fmt([r[k] for k in keep]) for r in rows)]
    head = [line for line in lines[: rule - 1] if line.strip() and not line.startswith(("Table:", "BEV IoU (%)"))]  # the caption
    tail = [re.sub(r" in \d+ s$", "", line) for line in lines[end:]]
    return "\n".join([*head, "...", *table, *tail]) + "\n"


def suite_smoke(command: str, shown: str) -> str:
    """The README's suite command into a temporary folder: its episode lines, then the summary
    table cut to :data:`SUITE_COLUMNS`."""
    stdout, _ = _job_stdout(command)
    episodes = [line for line in stdout.splitlines() if re.search(r" seed \d+: ", line)]
    head = stdout.splitlines()[0]
    table = [line for line in stdout.splitlines() if line.startswith("| ")]
    cols = [c.strip() for c in table[0].strip("|").split("|")]
    keep = [cols.index(c) for c in SUITE_COLUMNS]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in table[2:]]
    widths = [max(len(SUITE_COLUMNS[j]), *(len(r[k]) for r in rows)) for j, k in enumerate(keep)]
    numeric = [SUITE_COLUMNS[j] in ("episodes", "IoU veh") for j in range(len(keep))]

    def fmt(cells: list[str]) -> str:
        return "| " + " | ".join(c.rjust(w) if n else c.ljust(w) for c, w, n in zip(cells, widths, numeric, strict=True)) + " |"

    rule = "| " + " | ".join(("-" * (w - 1) + ":") if n else (":" + "-" * (w - 1)) for w, n in zip(widths, numeric, strict=True)) + " |"
    body = [fmt([r[k] for k in keep]) for r in rows]
    return "\n".join([head, *episodes, "", fmt(list(SUITE_COLUMNS)), rule, *body]) + "\n"


def suite_episodes(command: str, shown: str) -> str:
    """The suite command's first lines: the plan and one line per episode."""
    stdout, _ = _job_stdout(command)
    head = stdout.splitlines()[0]
    return "\n".join([head, *(line for line in stdout.splitlines() if re.search(r" seed \d+: ", line))]) + "\n"


#: marker name -> producer of the output of the code block above the marker.
PRODUCERS: dict[str, Callable[[str, str], str]] = {
    "closed-loop-episode": closed_loop_episode, "suite-smoke": suite_smoke, "suite-episodes": suite_episodes,
    "main-job": main_job, "shell": shell,
}  # fmt: skip


def outputs(path: Path = README) -> list[tuple[str, int, int, str, str]]:
    """(name, first, end, shown, produced) per marked output block of ``path``."""
    lines = path.read_text(encoding="utf-8").splitlines()
    blocks = _blocks(lines)
    found = []
    for i, line in enumerate(lines):
        m = MARKER.match(line)
        if m is None:
            continue
        name = m.group(1)
        if name not in PRODUCERS:
            raise SystemExit(f"{path.name}:{i + 1}: unknown output marker {name!r}; known: {sorted(PRODUCERS)}")
        source = [b for b in blocks if b[1] < i]
        shown = [b for b in blocks if b[0] == i + 1 and b[2] == "text"]
        if not shown or (name != "shell" and not source):
            raise SystemExit(f"{path.name}:{i + 1}: marker {name!r} needs a code block above it and a ```text block right below")
        code = "\n".join(lines[source[-1][0] + 1 : source[-1][1]]) if source else ""
        o0, o1, _ = shown[0]
        text = "\n".join(lines[o0 + 1 : o1]) + "\n"
        found.append((f"{path.name}:{name}:{i + 1}", o0 + 1, o1, text, PRODUCERS[name](code, text)))
    return found


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python docs/outputs.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--write", action="store_true", help="rewrite the output blocks with what the commands print now")
    args = ap.parse_args(argv)
    stale_all = []
    for path in FILES:
        found = outputs(path)
        stale = [name for name, _, _, shown, produced in found if shown != produced]
        stale_all += stale
        if args.write and stale:
            lines = path.read_text(encoding="utf-8").splitlines()
            for _name, first, end, _shown, produced in sorted(found, key=lambda f: -f[1]):
                lines[first:end] = produced.rstrip("\n").split("\n")
            path.write_text("\n".join(lines) + "\n", encoding="utf-8")
            print(f"rewrote {stale}")
    if args.write:
        return 0
    for name in stale_all:
        print(f"{name}: the output block differs from what its command prints today; run python docs/outputs.py --write")
    return 1 if stale_all else 0


if __name__ == "__main__":
    raise SystemExit(main())
