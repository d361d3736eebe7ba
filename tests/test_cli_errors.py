"""The program's user errors (issue 7): one line on stderr and exit code 2, a traceback only with --debug."""

from __future__ import annotations

from _cases import cli, write


def test_program_prints_one_line_and_exit_code_and_traceback_only_with_debug(tmp_path, env):
    bad = write(tmp_path / "bad.toml", "[heartbeat]\nmax_cycles = 0\n")
    r = cli("check", bad, env=env)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        f"error: {bad}: heartbeat.max_cycles: Input should be greater than or equal to 1 (got 0)"
    ]
    assert "Traceback" not in r.stderr
    r = cli("--debug", "check", bad, env=env)
    assert r.returncode == 2 and "Traceback" in r.stderr and "ConfigError" in r.stderr
    r = cli("run", tmp_path / "missing.toml", env=env)
    assert r.returncode == 2 and r.stderr.strip() == f"error: case file not found: {tmp_path / 'missing.toml'}"
    r = cli("run", bad, "--out", "/proc/heartpatch-not-writable", env=env)  # validation first: still the config
    assert r.returncode == 2 and "heartbeat.max_cycles" in r.stderr


def test_an_error_on_one_rank_stops_every_rank(tmp_path):
    """Under mpiexec, a user error raised on rank 1 alone (a file read before rank 0 wrote it) aborts every rank
    with its message, instead of leaving rank 0 waiting in its next collective for good."""
    import subprocess
    import sys

    from _cases import MPIEXEC

    script = tmp_path / "one_rank_fails.py"
    script.write_text(
        "import sys\n"
        "import heartpatch.cli as cli\n"
        "from mpi4py import MPI\n"
        "from heartpatch.errors import ConfigError\n"
        "def app(standalone_mode=False):\n"
        "    if MPI.COMM_WORLD.rank == 1:\n"
        "        raise ConfigError('rank 1 could not read passive.json')\n"
        "    MPI.COMM_WORLD.Barrier()  # rank 0 waits for rank 1 here\n"
        "    return 0\n"
        "cli.app = app\n"
        "cli.run()\n"
    )
    proc = subprocess.run(
        [MPIEXEC, "-n", "2", sys.executable, str(script)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode != 0
    assert "error: rank 1 could not read passive.json" in proc.stderr
