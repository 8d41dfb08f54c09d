"""A newcomer's first steps, as the README writes them (slow: ``make test-slow``).

A fresh ``git clone`` of this checkout's committed state, then the README's commands as they
stand there: the Quick start's ``make demo`` (set-up included, from nothing), and the "Python
API" snippet run as a script. Each is timed against the time the README promises for it, and
what it promises to write is checked. ``make test`` is the CI's own command (``.ci/run``), so it
is not repeated here.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def readme_section(text: str, heading: str) -> str:
    """The text of the README section whose ``## `` heading starts with ``heading``."""
    parts = re.split(r"^## ", text, flags=re.M)
    for part in parts:
        if part.startswith(heading):
            return part
    raise AssertionError(f"README.md: no section '## {heading}'")


def code_blocks(section: str, language: str) -> list[str]:
    """The fenced code blocks of ``language`` in ``section``."""
    return re.findall(rf"```{language}\n(.*?)```", section, flags=re.S)


@pytest.fixture(scope="module")
def clone(tmp_path_factory) -> Path:
    """A fresh clone of the committed state (what a newcomer gets from the repository)."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs git and a git checkout")
    dest = tmp_path_factory.mktemp("newcomer") / "lobby-sim"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(dest)], check=True)
    return dest


def test_quick_start_commands_are_the_makefile_targets(clone):
    readme = (clone / "README.md").read_text()
    block = code_blocks(readme_section(readme, "Quick start"), "sh")[0]
    commands = [line.split("#")[0].strip() for line in block.splitlines() if line.strip()]
    assert commands == ["make demo", "make test"]
    makefile = (clone / "Makefile").read_text()
    assert re.search(r"^demo:", makefile, re.M) and re.search(r"^test:", makefile, re.M)


def test_make_demo_from_nothing(clone):
    """`make demo` in the fresh clone: set-up, then the demo, in under 10 minutes."""
    t0 = time.perf_counter()
    proc = subprocess.run(["make", "demo", f"PYTHON={sys.executable}"], cwd=clone,
                          capture_output=True, text=True, timeout=1800)
    wall = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = clone / "demo_out"
    for name in ("report.md", "demo.rrd", "lobby.png", "manifest.json", "online/online.md"):
        assert (out / name).is_file(), name
    report = (out / "report.md").read_text()
    assert "| TFVT (pretrained) |" in report
    print(f"make demo from a fresh clone: {wall / 60:.1f} min")
    assert wall < 600, f"make demo took {wall / 60:.1f} min (the issue's bar: under 10)"


def test_python_api_snippet_runs_as_written(clone):
    """The README's "Python API" snippet, run as a script in an empty folder."""
    readme = (clone / "README.md").read_text()
    section = readme_section(readme, "The Python API")
    snippet = code_blocks(section, "python")[0]
    work = clone.parent / "api"
    work.mkdir()
    (work / "snippet.py").write_text(snippet)
    venv_python = clone / ".venv" / "bin" / "python"
    if not venv_python.is_file():  # the demo test made it; alone, set up first
        subprocess.run(["make", ".venv/.installed", f"PYTHON={sys.executable}"], cwd=clone,
                       check=True, capture_output=True, timeout=1800)
    t0 = time.perf_counter()
    proc = subprocess.run([str(venv_python), "snippet.py"], cwd=work, capture_output=True,
                          text=True, timeout=1800,
                          env={"PYTHONHASHSEED": "0", "PATH": "/usr/bin:/bin",
                               "HOME": str(Path.home())})
    wall = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stderr[-3000:]
    # The README says how long it takes ("takes about N s" or "N min"): hold it to that, with
    # slack for a busy machine.
    promised = re.search(r"takes about (\d+(?:\.\d+)?) ?(s|min)\b", section)
    assert promised, "README.md: the Python API section should say how long it takes"
    limit = float(promised.group(1)) * (60 if promised.group(2) == "min" else 1)
    print(f"README Python API snippet: {wall:.0f} s (README: about {limit:.0f} s)")
    assert wall < 2 * limit, f"the snippet took {wall:.0f} s, the README says {limit:.0f} s"
