"""Every command's output path is checked before any compute (issue 19): an existing file, a path below a file
or a read-only directory is refused at once with one ``error:`` line and exit code 2, and nothing is computed.

(Tests run as root here, and root passes every permission check, so "unwritable" is made real with a path whose
parent is a regular file and with ``/proc``, a read-only file system even for root.)
"""

from __future__ import annotations

import os
import resource
from pathlib import Path

import pytest

from _cases import TINY, cli, write
from heartpatch.errors import ConfigError
from heartpatch.outdir import check_output_dir


def commands(tmp_path: Path) -> dict[str, list[str]]:
    """Every command that writes results, with ``{out}`` where its output path goes."""
    case = write(tmp_path / "tiny.toml", TINY)
    study = write(
        tmp_path / "study.toml",
        '[study]\nname = "s"\n[base.geometry]\nresolution = "coarse"\n[variants.healthy]\ngroup = "baseline"\n',
    )
    return {
        "mesh": ["mesh", "--out", "{out}", "--resolution", "coarse"],
        "inflate": ["inflate", str(case), "--lv-pressure", "8", "--out", "{out}"],
        "run": ["run", str(case), "--out", "{out}"],
        "show": ["show", str(case), "--out", "{out}"],
        "circulation": ["circulation", "--out", "{out}"],
        "calibrate passive": ["calibrate", "passive", str(case), "--out", "{out}"],
        "calibrate activation": ["calibrate", "activation", str(case), "--out", "{out}"],
        "study": ["study", str(study), "--out", "{out}"],
        "report": ["report", "{out}"],
    }


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


BAD = {
    "an existing file": (lambda f: f, "exists and is not a directory"),
    "a path below a file": (lambda f: f / "results", "cannot be created: {file} is not a directory"),
    "a read-only file system": (lambda f: Path("/proc/heartpatch-results"), "cannot be created: /proc is not writable"),
}


@pytest.mark.parametrize("bad", list(BAD))
@pytest.mark.parametrize("command", list(commands(Path("/tmp"))))
def test_a_bad_output_path_is_refused_before_any_compute(tmp_path, command, bad):
    file = tmp_path / "results.txt"
    file.write_text("not a directory\n")
    make, message = BAD[bad]
    out = make(file)
    args = [a.replace("{out}", str(out)) for a in commands(tmp_path)[command]]
    cache = tmp_path.parent / f"{tmp_path.name}-cache"  # a fresh mesh cache: a mesh built would land here
    cpu0 = _children_cpu()
    res = cli(*args, env={**os.environ, "HEARTPATCH_CACHE": str(cache)}, timeout=300)
    seconds = _children_cpu() - cpu0
    assert res.returncode == 2, res.stderr
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert message.format(file=file) in lines[0] and str(out) in lines[0]
    # the (valid) inputs are read first, then the output is refused: nothing was computed or written. CPU time,
    # not wall time (the machine is shared): a refusal takes <= 2.4 s (the program's imports), the 0D circulation
    # run 9.5 s; every 3D command needs a mesh first, which would land in the fresh cache (coarse BiV: 4.1 s)
    assert seconds < 4.0, f"{command} used {seconds:.1f} s of CPU to refuse {out}"
    assert not cache.exists() or not any(cache.rglob("*")), list(cache.rglob("*"))
    assert file.read_text() == "not a directory\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["results.txt", "tiny.toml", "study.toml"])


def test_check_output_dir_accepts_what_can_be_written_and_creates_nothing(tmp_path):
    assert check_output_dir(tmp_path) == tmp_path
    deep = tmp_path / "a" / "b" / "c"
    assert check_output_dir(deep) == deep and not (tmp_path / "a").exists()
    assert list(tmp_path.iterdir()) == []  # the write probe is removed again
    (tmp_path / "f").write_text("")
    with pytest.raises(ConfigError, match=r"--out .*/f: exists and is not a directory"):
        check_output_dir(tmp_path / "f")
    with pytest.raises(ConfigError, match=r"DIR .*/f/x/y: cannot be created: .*/f is not a directory"):
        check_output_dir(tmp_path / "f" / "x" / "y", "DIR")
    with pytest.raises(ConfigError, match="/proc: directory is not writable"):
        check_output_dir("/proc")
